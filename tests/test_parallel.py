"""Data-parallel training: a Mesh + NamedSharding over 1 or 4 (simulated CPU) devices gives the
same loss trajectory and parameters for the same global batch."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

from ffan_jax.checkpoints import load_trained
from ffan_jax.config import apply_overrides, load_config
from ffan_jax.train.parallel import data_mesh, scale_for_devices

TRAIN = """
import json, sys
import jax
from ffan_jax.config import apply_overrides, load_config
from ffan_jax.train.trainer import train_stage
data, run, LR = sys.argv[1], sys.argv[2], float(sys.argv[3])
over = [f"{s}.{k}={v}" for s in ("flownet", "picknet")
        for k, v in (("steps", 8), ("log_every", 1), ("eval_every", 100), ("ckpt_every", 100),
                     ("batch_size", 4), ("lr", LR))]
cfg = apply_overrides(load_config("test"), over)
cfg["data"]["dir"] = data
train_stage(cfg, run + "/flownet", "flownet", progress=False)
train_stage(cfg, run + "/picknet", "picknet", flownet_dir=run + "/flownet", progress=False)
print(json.dumps({"devices": jax.device_count()}))
"""


def _train(tiny_data, run, devices, lr=1e-4):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    out = subprocess.run(
        [sys.executable, "-c", TRAIN, tiny_data, run, str(lr)],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1])["devices"] == devices

    def losses(stage):
        rows = [json.loads(x) for x in open(os.path.join(run, stage, "metrics.jsonl"))]
        return np.array([r["loss"] for r in rows if r["kind"] == "train"])

    return losses("flownet"), losses("picknet")


@pytest.mark.slow
def test_four_devices_match_one(tiny_data, tmp_path):
    one, four = str(tmp_path / "one"), str(tmp_path / "four")
    f1, p1 = _train(tiny_data, one, 1)
    f4, p4 = _train(tiny_data, four, 4)
    assert len(f1) == len(f4) == 8 and len(p1) == len(p4) == 8
    # Step 1's loss and step 2's (after one update) agree to float32 rounding: the sharded
    # gradient is the whole batch's. Later steps drift by rounding that Adam amplifies (its
    # first steps move every parameter by ~lr whatever the gradient's size, so a rounding-level
    # gradient can flip a step's sign); the drift stays far below a wrong gradient's effect.
    np.testing.assert_allclose(f4[:2], f1[:2], rtol=1e-6)
    # (PickNet reads each run's own FlowNet, which already carries that drift.)
    np.testing.assert_allclose(p4[:2], p1[:2], rtol=1e-4)
    np.testing.assert_allclose(f4, f1, rtol=3e-3)
    np.testing.assert_allclose(p4, p1, rtol=3e-3)
    for stage in ("flownet", "picknet"):
        a = jax.tree.leaves(nnx.state(load_trained(os.path.join(one, stage), stage)[0], nnx.Param))
        b = jax.tree.leaves(nnx.state(load_trained(os.path.join(four, stage), stage)[0], nnx.Param))
        diff = max(
            float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(a, b, strict=True)
        )
        # 8 Adam steps at lr 1e-4 move a parameter by up to 8e-4. Measured: 5.4e-5 (FlowNet)
        # and 2.0e-4 (PickNet, whose input flow comes from each run's own FlowNet).
        assert diff < {"flownet": 2e-4, "picknet": 4e-4}[stage], (stage, diff)


def test_batch_rule_and_errors():
    cfg = load_config("test")
    scaled = scale_for_devices(cfg, ["flownet"], 4)
    assert scaled["flownet"]["batch_size"] == 4 * cfg["flownet"]["batch_size"]
    assert scaled["flownet"]["lr"] == pytest.approx(4 * cfg["flownet"]["lr"])
    assert scaled["picknet"] == cfg["picknet"]
    assert data_mesh(4).size == jax.device_count()
    if jax.device_count() > 1:
        with pytest.raises(ValueError, match="does not split"):
            data_mesh(jax.device_count() + 1)
    from ffan_jax.train.parallel import init_distributed

    with pytest.raises(ValueError, match="go together"):
        init_distributed("localhost:1234", None, None)
    for bad in (0, -5, 2.5, True):
        with pytest.raises(ValueError, match="positive whole number"):
            init_distributed("localhost:1234", 2, 0, timeout_s=bad)
    apply_overrides(cfg, [])  # unchanged config still composes


@pytest.mark.slow
def test_scaling_bench_runs_and_plots(tmp_path):
    import json

    from ffan_jax.eval.scaling import bench_scaling

    res = bench_scaling(
        str(tmp_path), sizes=(8, 16), grids=(4,), points=(100,), hypotheses=(64,), repeats=1
    )
    assert [r["samples"] for r in res["epoch"]] == [8, 16]
    assert all(r["epoch_seconds"] > 0 for r in res["epoch"])
    assert res["policy"][0]["nodes"] == 16 and res["ransac"][0]["ransac_ms"] > 0
    assert json.load(open(tmp_path / "scaling.json"))["devices"] == jax.device_count()
    assert (tmp_path / "scaling.png").read_bytes()[:4] == b"\x89PNG"


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


CHECK_CONFIG = """
import sys
from ffan_jax.config import load_config
from ffan_jax.train.runs import check_run_config
cfg = load_config("test")
for _ in range(int(sys.argv[2])):
    check_run_config(sys.argv[1], cfg, "flownet", True)
"""


def test_concurrent_run_config_checks_never_read_a_partial_file(tmp_path):
    """Three processes checking one run directory's config.json at once, as every process of a
    multi-process run did at start-up: none may read the file half written. Against the code
    before the fix (an in-place `open(path, "w")`) a reader raised JSONDecodeError."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CHECK_CONFIG, str(tmp_path), "400"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=240)[0].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], "\n".join(o[-1500:] for o in outs)
    assert json.loads((tmp_path / "config.json").read_text())["flownet"]
    assert [f.name for f in tmp_path.iterdir()] == ["config.json"]  # no temporary file left


def test_only_the_first_process_checks_the_run_config(tmp_path, monkeypatch):
    """A process other than the first neither reads nor writes RUN/config.json: it waits for
    the first at a barrier (none here, in a one-process run). A file being written by the first
    process is what the others used to read."""
    from ffan_jax.train import runs

    (tmp_path / "config.json").write_text('{"seed": ')  # the first process is writing it
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    runs.check_run_config(str(tmp_path), load_config("test"), "flownet", resume=False)
    assert (tmp_path / "config.json").read_text() == '{"seed": '
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    with pytest.raises(json.JSONDecodeError):
        runs.check_run_config(str(tmp_path), load_config("test"), "flownet", resume=False)


def _log_text(path, limit: int = 8000) -> str:
    """A process log for a failure message: without the C++ stack-trace frames JAX prints when
    it aborts, so that what the process did before (a Python traceback, say) is not cut off."""
    lines = [x for x in path.read_text().splitlines() if not x.lstrip().startswith("@ 0x")]
    return "\n".join(lines)[-limit:]


@pytest.mark.slow
def test_two_processes_match_one(tiny_data, tmp_path):
    """Multi-host on one machine: 2 processes joined by jax.distributed (gloo on CPU)."""
    cmd = [sys.executable, "-m", "ffan_jax.cli", "train", "--config", "test", "--stage", "flownet"]
    for k, v in (("steps", 8), ("log_every", 1), ("eval_every", 4), ("ckpt_every", 4),
                 ("batch_size", 4), ("lr", 1e-4)):  # fmt: skip
        cmd += ["--set", f"flownet.{k}={v}"]
    cmd += ["--set", f"data.dir={tiny_data}"]
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    subprocess.run([*cmd, "--run-dir", one], check=True, capture_output=True)
    port = _free_port()
    # Each process writes to its own file: with pipes read one process after the other, a
    # process whose unread output filled the pipe buffer would block while its peer waited
    # for it in a collective. (Measured: process 1 writes about 350 bytes, so this is not what
    # hung the test before; a failure now shows both processes' logs.)
    logs = [tmp_path / f"process{i}.log" for i in range(2)]
    procs = []
    for i in range(2):
        with open(logs[i], "w") as log:
            procs.append(
                subprocess.Popen(
                    [*cmd, "--run-dir", two, "--coordinator", f"localhost:{port}"]
                    + ["--num-processes", "2", "--process-id", str(i)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
    try:
        for p in procs:
            p.wait(timeout=300)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    for p in procs:
        assert p.returncode == 0, "\n".join(f"{x.name}:\n{_log_text(x)}" for x in logs)

    def losses(run):
        rows = [json.loads(x) for x in open(os.path.join(run, "flownet", "metrics.jsonl"))]
        return np.array([r["loss"] for r in rows if r["kind"] == "train"])

    a, b = losses(one), losses(two)
    assert len(a) == len(b) == 8  # one log, written by process 0 only
    np.testing.assert_allclose(b[:2], a[:2], rtol=1e-6)
    np.testing.assert_allclose(b, a, rtol=3e-3)


@pytest.mark.parametrize("killed", [1, 0])
def test_a_peer_killed_at_start_up_ends_the_other_within_60_s(tmp_path, killed):
    """Two processes of one multi-host run; one is killed before it can join. The other must
    end non-zero, saying what it waited for, within 60 s (the default --dist-timeout is 30 s),
    instead of waiting for ever."""
    import time

    from ffan_jax.train.parallel import DIST_TIMEOUT_S

    cmd = [sys.executable, "-m", "ffan_jax.cli", "train", "--config", "test", "--stage", "flownet"]
    cmd += ["--run-dir", str(tmp_path / "run"), "--coordinator", f"localhost:{_free_port()}"]
    cmd += ["--num-processes", "2"]
    procs = [
        subprocess.Popen(
            [*cmd, "--process-id", str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    procs[killed].kill()  # at start-up: Python has not even imported JAX yet
    t0 = time.monotonic()
    survivor = procs[1 - killed]
    try:
        _, err = survivor.communicate(timeout=120)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    elapsed = time.monotonic() - t0
    assert survivor.returncode != 0, err[-2000:]
    assert elapsed < 60, f"the surviving process took {elapsed:.0f} s to give up"
    assert f"joining process {1 - killed} of 2" in err
    assert f"bounded to {DIST_TIMEOUT_S} s" in err  # the CLI's default is the library's
    assert "Deadline Exceeded" in err or "fatal errors" in err, err[-2000:]
    assert not (tmp_path / "run" / "flownet" / "checkpoints").exists()
