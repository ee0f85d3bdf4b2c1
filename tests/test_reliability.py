"""Faults and user errors: a training run killed at a random moment resumes to the same
parameters, and every command fails with a one-line reason (no traceback) on bad input."""

import glob
import json
import os
import random
import signal
import subprocess
import sys
import time

import jax
import numpy as np
from flax import nnx

from ffan_jax.checkpoints import load_trained

FFAN = [sys.executable, "-m", "ffan_jax.cli"]


def _train_cmd(data, run, resume=False):
    cmd = [*FFAN, "train", "--config", "test", "--stage", "flownet", "--run-dir", run]
    cmd += ["--set", f"data.dir={data}", "--set", "flownet.ckpt_every=3"]
    cmd += ["--set", "flownet.steps=24", "--set", "flownet.eval_every=100"]
    return cmd + (["--resume"] if resume else [])


def _params(run):
    model, _ = load_trained(os.path.join(run, "flownet"), "flownet")
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def test_training_killed_at_a_random_moment_resumes_exactly(tiny_data, tmp_path):
    full, killed = str(tmp_path / "full"), str(tmp_path / "killed")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    subprocess.run(_train_cmd(tiny_data, full), check=True, env=env, capture_output=True)
    proc = subprocess.Popen(
        _train_cmd(tiny_data, killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    ckpts = os.path.join(killed, "flownet", "checkpoints")
    # A random moment: after a random checkpoint of the first half (every 3 steps of 24) is
    # complete, then up to a quarter second later, which may cut the next save short. Waiting
    # for a checkpoint, not for a time, keeps the kill part-way on a fast machine: a fixed
    # delay of up to 1 s after the first checkpoint let all 24 steps finish there.
    rng = random.Random(os.getpid())
    target = rng.choice([3, 6, 9, 12])
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        steps = [
            int(os.path.basename(p))
            for p in glob.glob(os.path.join(ckpts, "*"))
            if os.path.basename(p).isdigit()
        ]
        if steps and max(steps) >= target:
            break
        time.sleep(0.01)
    time.sleep(rng.uniform(0.0, 0.25))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    names = [os.path.basename(p) for p in glob.glob(os.path.join(ckpts, "*"))]
    done = [int(n) for n in names if n.isdigit()]  # a save cut short leaves a *-tmp dir
    assert done and max(done) < 24, (target, done)  # killed part-way, not after the end
    out = subprocess.run(
        _train_cmd(tiny_data, killed, resume=True), env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    for a, b in zip(_params(full), _params(killed), strict=True):
        np.testing.assert_array_equal(a, b)

    # The log reads as one run: the rows the killed run wrote after its last checkpoint are
    # dropped on resume, so the training rows are the uninterrupted run's, step for step.
    def train_rows(run):
        rows = [json.loads(x) for x in open(os.path.join(run, "flownet", "metrics.jsonl"))]
        return [(r["step"], r["loss"]) for r in rows if r["kind"] == "train"]

    assert train_rows(killed) == train_rows(full)


def _run(args):
    return subprocess.run([*FFAN, *args], capture_output=True, text=True)


def test_user_errors_exit_nonzero_with_one_line(tmp_path):
    cases = [
        ["eval", "--set", "nope"],
        ["eval", "--method", "nope"],
        ["eval", "--ckpt", str(tmp_path / "missing")],
        ["train", "--config", str(tmp_path / "missing.py")],
        ["train", "--config", "test", "--set", "flownet.nope=1"],
        ["train", "--config", "test", "--set", "data.dir=" + str(tmp_path / "none")],
        ["bundle", str(tmp_path / "nothing")],
        ["paper", "table9"],
        ["plot-train", str(tmp_path)],
        ["data", "validate", "--out", str(tmp_path / "none")],
        ["goals", "show", "--dir", str(tmp_path), "--set", "hard"],
        ["sim-sweep", "--actions", "0"],
    ]
    for args in cases:
        out = _run(args)
        assert out.returncode != 0, args
        err = out.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ffan "), (args, out.stderr[-1500:])
        assert "Traceback" not in out.stderr, args
