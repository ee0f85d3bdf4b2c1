"""The package's structure (docs/architecture.md): one config system with typed overrides, the
registries, the project's own error types in the CLI, and the one geometry layer."""

import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from ffan_jax.config import apply_overrides, load_config
from ffan_jax.errors import FfanError, InputError


def test_overrides_are_typed_and_checked():
    cfg = load_config("test")
    assert apply_overrides(cfg, ["flownet.lr=5"])["flownet"]["lr"] == 5.0  # int for a float
    for bad in ("flownet.lr=abc", "flownet.steps=2.5", "flownet.augment.rotate=1"):
        with pytest.raises(InputError, match="is not"):
            apply_overrides(cfg, [bad])
    with pytest.raises(InputError, match="unknown config field"):
        apply_overrides(cfg, ["flownet.lrr=1"])
    # Only the overridden field changes; the rest is the config as loaded, types and all.
    out = apply_overrides(cfg, ["flownet.steps=7"])
    assert out["flownet"].pop("steps") == 7 and cfg["flownet"].pop("steps") != 7
    assert out == cfg


def test_configs_are_found_by_package_path_from_any_directory(tmp_path):
    code = "from ffan_jax.config import load_config; print(load_config('test')['name'])"
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "test"
    with pytest.raises(FileNotFoundError, match="the experiments are"):
        load_config("no_such_experiment")


def test_cli_turns_only_the_projects_errors_into_one_line(monkeypatch, capsys):
    from ffan_jax import cli
    from ffan_jax.cli import data

    def user_error(args):
        raise InputError("a bad value")

    def bug(args):
        raise TypeError("a bug")

    monkeypatch.setattr(data, "_render_fold", user_error)
    assert cli.main(["render-fold"]) == 2
    assert capsys.readouterr().err.strip() == "ffan render-fold: error: a bad value"
    monkeypatch.setattr(data, "_render_fold", bug)
    with pytest.raises(TypeError, match="a bug"):
        cli.main(["render-fold"])


def test_registries_name_the_import_that_registers_a_baseline():
    import ffan_jax.baselines.ffn  # noqa: F401
    from ffan_jax.checkpoints import METHODS, STAGES, stage_info
    from ffan_jax.models import create_model

    assert {"flownet", "align_flownet", "picknet", "ffn_flownet", "ffn_picknet"} <= set(STAGES)
    assert {"ffan", "ffan-gt", "ffan-noalign", "ffan-gtflow", "ffn"} <= set(METHODS)
    assert stage_info("ffn_picknet").flow_stage == "ffn_flownet"
    with pytest.raises(InputError, match="import ffan_jax.baselines.ffn"):
        stage_info("no_such_stage")
    with pytest.raises(InputError, match="import ffan_jax.baselines.ffn"):
        create_model("no_such_model", {})


def test_one_rotation_for_numpy_and_jax():
    from ffan_jax.geometry import corner_ids, inner_corner_ids, rotate_xy

    rng = np.random.default_rng(0)
    x = rng.normal(size=(9, 3))
    c, t = np.array([0.1, -0.2]), np.array([0.3, 0.05])
    out = rotate_xy(x, 0.7, c, t)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    assert np.allclose(out[:, 2], x[:, 2])
    assert np.allclose(
        np.linalg.norm(out[:, :2] - c - t, axis=1), np.linalg.norm(x[:, :2] - c, axis=1)
    )
    got = rotate_xy(jnp.asarray(x, jnp.float32), jnp.float32(0.7), jnp.asarray(c), jnp.asarray(t))
    assert np.allclose(np.asarray(got), out, atol=1e-6)
    assert corner_ids(5).tolist() == [0, 4, 20, 24]
    assert inner_corner_ids(5).tolist() == [6, 8, 16, 18]


def test_the_project_errors_are_the_builtin_types_too():
    from ffan_jax.errors import DivergedError, InputTypeError, MissingFileError

    assert issubclass(InputError, ValueError) and issubclass(InputTypeError, TypeError)
    assert issubclass(MissingFileError, FileNotFoundError)
    assert issubclass(DivergedError, FloatingPointError)
    assert all(issubclass(e, FfanError) for e in (InputError, MissingFileError, DivergedError))
    assert os.path.isdir(os.path.dirname(load_config("test")["config_path"]))
