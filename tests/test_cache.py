"""The FFAN_HOME cache: datasets and runs outside the checkout, keyed by config hash."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from ffan_jax import cache
from ffan_jax.cli import main
from ffan_jax.config import apply_overrides, load_config
from ffan_jax.data import cache as data_cache
from ffan_jax.data.generate import DataConfig, _check_config
from ffan_jax.train.runs import check_run_config, stage_config
from ffan_jax.train.trainer import train_stage

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_hash_is_stable_and_keyed_by_content(monkeypatch, tmp_path):
    a = {"b": 1, "a": [1, 2]}
    assert cache.config_hash(a) == cache.config_hash({"a": [1, 2], "b": 1})
    assert cache.config_hash(a) != cache.config_hash({"b": 2, "a": [1, 2]})
    monkeypatch.setenv("FFAN_HOME", str(tmp_path / "home"))
    d1 = data_cache.dataset_dir({"grid": 25, "episodes": {"train": 10, "val": 2, "test": 0}})
    d2 = data_cache.dataset_dir({"grid": 25, "episodes": {"train": 11, "val": 2, "test": 0}})
    assert d1.startswith(str(tmp_path / "home")) and d1 != d2
    cfg = {"name": "x", "data": {"dir": "cache", "grid": 25}, "flownet": {"lr": 1e-3}}
    assert data_cache.resolve_data_dir(cfg)["data"]["dir"] == data_cache.dataset_dir(cfg["data"])
    assert cfg["data"]["dir"] == "cache"  # not modified in place
    other = {**cfg, "flownet": {"lr": 3e-4}}
    assert data_cache.run_dir(cfg) != data_cache.run_dir(other)
    assert data_cache.run_dir(cfg) == data_cache.run_dir({**cfg, "config_path": "/elsewhere/x.py"})


def test_the_data_sections_action_keys_the_dataset_and_unknown_keys_are_refused():
    # data.action was once dropped on the way to the cache key, so a dataset drawn with other
    # picks shared the default's directory. Now it keys the directory and reaches DataConfig.
    base = {"grid": 25, "episodes": {"train": 10, "val": 2, "test": 0}}
    mine = {**base, "action": {"corner_prob": 0.5}}
    assert data_cache.dataset_dir(base) != data_cache.dataset_dir(mine)
    assert data_cache.data_config(mine).action.corner_prob == 0.5
    assert data_cache.data_config(base).action == DataConfig().action
    assert data_cache.dataset_dir({**base, "action": {}}) == data_cache.dataset_dir(base)
    with pytest.raises(ValueError, match=r"unknown data config keys \['epsiodes'\]"):
        data_cache.data_config({**base, "epsiodes": 3})
    with pytest.raises(ValueError, match=r"unknown data.action keys \['corner'\]"):
        data_cache.data_config({**base, "action": {"corner": 0.5}})
    data_cache.data_config({**base, "dir": "cache", "train_shards": 2, "max_episode_step": 1})
    # So does data.sim, the simulator's settings (ClothConfig overrides); none keeps the key.
    stable = {**base, "sim": {"vertical_drag": 50.0}}
    assert data_cache.dataset_dir(stable) != data_cache.dataset_dir(base)
    assert data_cache.dataset_dir({**base, "sim": {}}) == data_cache.dataset_dir(base)
    assert data_cache.data_config(stable).cloth_config().vertical_drag == 50.0
    with pytest.raises(ValueError, match=r"unknown simulator settings \['drag'\]"):
        data_cache.data_config({**base, "sim": {"drag": 50.0}})


def test_another_simulator_gets_another_dataset_and_run_directory(monkeypatch):
    """The key covers every simulator setting, not only the config's: a changed ClothConfig
    default, MuJoCo version or physics revision (here SIM_REVISION) moves both the dataset's
    and the run's directory, so a stale cache is never opened for the new simulator."""
    import ffan_jax.sim.cloth as cloth

    data = {"dir": "cache", "grid": 25, "episodes": {"train": 10, "val": 2, "test": 0}}
    cfg = {"name": "x", "data": data, "flownet": {"lr": 1e-3}}
    before = data_cache.dataset_dir(data), data_cache.run_dir(cfg)
    monkeypatch.setattr(cloth, "SIM_REVISION", cloth.SIM_REVISION + 1)
    after = data_cache.dataset_dir(data), data_cache.run_dir(cfg)
    assert before[0] != after[0] and before[1] != after[1]
    monkeypatch.undo()
    assert (data_cache.dataset_dir(data), data_cache.run_dir(cfg)) == before
    # A run on data outside the cache keeps the config's own hash.
    local = {**cfg, "data": {**data, "dir": "datasets/folds"}}
    body = {k: v for k, v in local.items()}
    assert data_cache.run_dir(local).endswith(cache.config_hash(body))


def test_a_cache_made_with_another_config_is_refused_naming_both_hashes(tmp_path):
    d = str(tmp_path / "data")
    old, new = DataConfig(seed=1, grid=10), DataConfig(seed=2, grid=10)
    _check_config(d, old)
    with pytest.raises(ValueError) as e:
        _check_config(d, new)
    h_old, h_new = cache.config_hash(old.to_json()), cache.config_hash(new.to_json())
    assert h_old in str(e.value) and h_new in str(e.value)

    cfg = apply_overrides(load_config(os.path.join(ROOT, "experiments", "test.py")), [])
    run = str(tmp_path / "run")
    check_run_config(run, cfg, "flownet", resume=False)
    changed = apply_overrides(cfg, ["flownet.lr=0.1"])
    with pytest.raises(ValueError) as e:
        check_run_config(run, changed, "flownet", resume=True)
    with open(os.path.join(run, "config.json")) as f:
        have = json.load(f)
    want = stage_config(changed, "flownet")
    assert cache.config_hash(have) in str(e.value) and cache.config_hash(want) in str(e.value)
    assert "differs in ['flownet']" in str(e.value)


def test_a_run_resumes_from_the_cache_after_the_checkout_is_gone(tiny_data, tmp_path, monkeypatch):
    """Train part of a run from one checkout, delete it, and continue with `ffan train
    --resume` from a fresh one: the run lives in FFAN_HOME and picks up where it stopped."""
    monkeypatch.setenv("FFAN_HOME", str(tmp_path / "home"))
    sets = [f"data.dir={tiny_data}", "flownet.steps=12", "flownet.ckpt_every=6"]

    def checkout(name):
        d = tmp_path / name
        (d / "experiments").mkdir(parents=True)
        shutil.copy(os.path.join(ROOT, "experiments", "test.py"), d / "experiments" / "test.py")
        return d

    first = checkout("clone1")
    monkeypatch.chdir(first)
    cfg = apply_overrides(load_config("test"), sets)
    run = data_cache.run_dir(cfg)
    train_stage(cfg, os.path.join(run, "flownet"), "flownet", stop_after=6, progress=False)
    shutil.rmtree(first)

    second = checkout("clone2")
    monkeypatch.chdir(second)
    argv = ["train", "--config", "test", "--stage", "flownet", "--resume"]
    assert main(argv + sum((["--set", s] for s in sets), [])) == 0
    assert os.path.realpath(second / "runs" / "test") == os.path.realpath(run)
    with open(os.path.join(run, "flownet", "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    starts = [r["step"] for r in rows if r["kind"] == "data"]
    assert starts == [0, 6]  # the second process started from the first one's checkpoint
    assert max(r["step"] for r in rows) == 12


def test_a_bundle_made_under_another_home_finds_its_dataset_here(monkeypatch, tmp_path):
    """A stage records its cache dataset by absolute path; another machine's FFAN_HOME is mapped
    to this one's folds-HASH, and a missing one is named with how to make it."""
    monkeypatch.setenv("FFAN_HOME", str(tmp_path / "home"))
    name = "folds-0123456789ab"
    elsewhere = str(tmp_path / "other" / "datasets" / name)
    with pytest.raises(FileNotFoundError, match="ffan data generate"):
        data_cache.locate_data_dir(elsewhere)
    here = tmp_path / "home" / "datasets" / name
    here.mkdir(parents=True)
    assert data_cache.locate_data_dir(elsewhere) == str(here)
    assert data_cache.locate_data_dir(str(tmp_path / "home")) == str(tmp_path / "home")
    assert data_cache.locate_data_dir("datasets/folds") == "datasets/folds"  # not a cache path


def test_a_procedural_only_flownet_is_reused_across_datasets_and_nothing_else_is(
    tiny_data, tmp_path
):
    """A FlowNet stage that drew every sample procedurally read the simulator data only for
    validation, so a run on another dataset (same grid) may reuse it, and reused.json names the
    dataset its rows were measured on. A stage that trained on the data, or another grid, is
    refused."""
    from ffan_jax.train.runs import reuse_stage

    proc = {"fraction": 1.0, "pretrain_steps": 0, "generator": {}}
    cfg = apply_overrides(load_config(os.path.join(ROOT, "experiments", "test.py")), [])
    cfg["data"]["dir"] = tiny_data
    cfg["flownet"] = {**cfg["flownet"], "steps": 2, "procedural": proc}
    src = str(tmp_path / "src" / "flownet")
    train_stage(cfg, src, "flownet", progress=False)
    other_data = {**cfg["data"], "dir": str(tmp_path / "folds-other"), "seed": 7}
    other = {**cfg, "data": other_data}
    assert reuse_stage(src, other, str(tmp_path / "r1"), "flownet") == 2
    with open(tmp_path / "r1" / "reused.json") as f:
        assert json.load(f)["validated_on_data"]["dir"] == tiny_data
    with pytest.raises(ValueError, match=r"differs in \['data'\]"):
        reuse_stage(
            src, {**cfg, "data": {**other_data, "grid": 12}}, str(tmp_path / "r2"), "flownet"
        )
    trained_on_data = {**cfg["flownet"], "procedural": {**proc, "fraction": 0.5}}
    src2 = str(tmp_path / "src2" / "flownet")
    train_stage({**cfg, "flownet": trained_on_data}, src2, "flownet", progress=False)
    with pytest.raises(ValueError, match=r"differs in \['data'\]"):
        reuse_stage(src2, {**other, "flownet": trained_on_data}, str(tmp_path / "r3"), "flownet")
