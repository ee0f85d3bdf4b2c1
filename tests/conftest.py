import os
import tempfile

# A persistent XLA compilation cache shared by every process of a test run (the xdist workers
# and the CLI subprocesses tests start, which inherit the environment): a program compiles
# once per machine instead of once per process or per fresh closure. Set before JAX is
# imported; an existing JAX_COMPILATION_CACHE_DIR is kept.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(tempfile.gettempdir(), f"ffan_jax-test-xla-cache-{os.getuid()}"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# The same for this process, should a plugin have imported JAX first.
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes",
    int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
)

from ffan_jax.sim import ClothConfig, ClothSim  # noqa: E402


@pytest.fixture(scope="session")
def sim25():
    sim = ClothSim(ClothConfig(grid=25))
    yield sim
    sim.close()


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """A 10 x 10 fold dataset (6 + 2 episodes of 1-2 actions), made once per session."""
    from ffan_jax.data.actions import ActionConfig
    from ffan_jax.data.generate import DataConfig, generate

    d = str(tmp_path_factory.mktemp("tds"))
    generate(
        DataConfig(
            seed=7,
            grid=10,
            episodes={"train": 6, "val": 2, "test": 0},
            episodes_per_shard=2,
            action=ActionConfig(min_actions=1, max_actions=2),
        ),
        d,
        workers=1,
    )
    return d


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_data, tmp_path_factory):
    """A briefly trained FlowNet + PickNet on `tiny_data`, laid out as a bundled checkpoint."""
    from ffan_jax.config import apply_overrides, load_config
    from ffan_jax.train.trainer import train_stage

    cfg = apply_overrides(load_config("test"), ["flownet.steps=6", "picknet.steps=4"])
    cfg["data"]["dir"] = tiny_data
    root = str(tmp_path_factory.mktemp("ckpt"))
    train_stage(cfg, os.path.join(root, "flownet"), "flownet", progress=False)
    train_stage(
        cfg,
        os.path.join(root, "picknet"),
        "picknet",
        flownet_dir=os.path.join(root, "flownet"),
        progress=False,
    )
    return root


@pytest.fixture(scope="session")
def tiny_goals(tmp_path_factory):
    """Goal sets on a 10 x 10 cloth: two scripted goals, aligned and hard, plus multistep."""
    from ffan_jax.data.goals import _assemble, multistep_goals, rotated, scripted_goals

    d = str(tmp_path_factory.mktemp("goals"))
    sim = ClothSim(ClothConfig(grid=10))
    scripts = scripted_goals(10)
    names = ["one-corner-in-centre-x-y-", "opposite-corners-in-meet-x-y-"]
    aligned = _assemble("aligned", {k: scripts[k] for k in names}, sim, None)
    aligned.save(os.path.join(d, "aligned.npz"))
    rotated(aligned, "hard").save(os.path.join(d, "hard.npz"))
    ms = multistep_goals(10)
    first = next(iter(ms))
    _assemble("multistep", {first: ms[first]}, sim, None).save(os.path.join(d, "multistep.npz"))
    sim.close()
    return d


@pytest.fixture(scope="session")
def tiny_ffn_ckpt(tiny_data, tmp_path_factory):
    """A briefly trained FFN FlowNet + PickNet on `tiny_data` (32 px), as a bundled checkpoint."""
    from ffan_jax.config import apply_overrides, load_config
    from ffan_jax.train.trainer import train_stage

    cfg = apply_overrides(load_config("test"), ["ffn_flownet.steps=6", "ffn_picknet.steps=4"])
    cfg["data"]["dir"] = tiny_data
    root = str(tmp_path_factory.mktemp("ffn"))
    out = train_stage(cfg, os.path.join(root, "ffn_flownet"), "ffn_flownet", progress=False)
    assert np.isfinite(out["flow_error_mm"])
    out = train_stage(
        cfg,
        os.path.join(root, "ffn_picknet"),
        "ffn_picknet",
        flownet_dir=os.path.join(root, "ffn_flownet"),
        progress=False,
    )
    assert np.isfinite(out["loss"]) and 0 <= out["pick1_accuracy"] <= 1
    return root
