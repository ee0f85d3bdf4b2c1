"""The `ffan` command: pictures are written, user errors exit 2 with one line."""

import subprocess
import sys

import pytest

from ffan_jax.cli import main


def test_render_fold_writes_png(tmp_path):
    out = tmp_path / "fold.png"
    assert main(["render-fold", "--out", str(out), "--grid", "12"]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_user_error_is_one_line_without_traceback(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ffan_jax.cli",
            "render-fold",
            "--grid",
            "2",
            "--out",
            str(tmp_path / "x.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "grid must be >= 3" in proc.stderr


def test_unknown_subcommand_exits_nonzero():
    with pytest.raises(SystemExit) as e:
        main(["no-such-command"])
    assert e.value.code != 0


def test_run_link_replaced_atomically_and_directory_kept(tmp_path, capsys):
    """runs/NAME: a stale link (another arm's) is replaced, a racing arm's link already there
    is no error, and a real directory is left alone."""
    import os

    from ffan_jax.train.experiment import link_run as _link

    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    os.makedirs(a)
    os.makedirs(b)
    link = str(tmp_path / "runs" / "x")
    _link(link, a)
    assert os.readlink(link) == a
    _link(link, b)  # another run of the same name: the link now points at it
    assert os.readlink(link) == b
    _link(link, b)
    assert os.readlink(link) == b and sorted(os.listdir(tmp_path / "runs")) == ["x"]
    real = str(tmp_path / "runs" / "y")
    os.makedirs(real)
    _link(real, a)
    assert os.path.isdir(real) and not os.path.islink(real)
    assert "is a directory, not a link" in capsys.readouterr().err


def test_run_link_race_with_another_arm(tmp_path, monkeypatch):
    """Another arm creates runs/NAME between this run's check and its link: no FileExistsError."""
    import os

    from ffan_jax.train import experiment

    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    os.makedirs(a)
    os.makedirs(b)
    link = str(tmp_path / "x")
    os.symlink(a, link)  # made by the other arm after this one looked
    monkeypatch.setattr(experiment.os.path, "islink", lambda p: False)
    monkeypatch.setattr(experiment.os.path, "exists", lambda p: False)
    experiment.link_run(link, b)
    monkeypatch.undo()
    assert os.readlink(link) == b


def test_flow_average_choices_are_the_policys():
    """`--flow-average` (eval, flow-eval) offers exactly `policy.FLOW_AVERAGES`, written out in
    the CLI so that parsing needs no jax; a bad one is refused by argparse."""
    from ffan_jax.cli import build_parser
    from ffan_jax.policy import FLOW_AVERAGES

    parser = build_parser()
    for cmd in (["eval"], ["flow-eval", "some/flownet"]):
        for a in FLOW_AVERAGES:
            assert parser.parse_args([*cmd, "--flow-average", a]).flow_average == a
        with pytest.raises(SystemExit):
            parser.parse_args([*cmd, "--flow-average", "quarter"])


def test_bundle_alignment_source_choices_and_errors(capsys):
    """`ffan bundle --alignment-on` offers exactly `flow_eval.ALIGNMENT_SOURCES`; without
    `--choose-alignment`, or a sample count for the validation split, it is a one-line user
    error before anything is read (`bundle_run`'s checks, by its parameter names)."""
    from ffan_jax.cli import build_parser
    from ffan_jax.train.flow_eval import ALIGNMENT_SOURCES

    parser = build_parser()
    for s in ALIGNMENT_SOURCES:
        assert parser.parse_args(["bundle", "r", "--alignment-on", s]).alignment_on == s
    with pytest.raises(SystemExit):
        parser.parse_args(["bundle", "r", "--alignment-on", "goals"])
    for extra, msg in (
        (["--alignment-on", "procedural"], "need choose_alignment_too"),
        (["--choose-alignment", "--alignment-samples", "9"], "(alignment_source='procedural')"),
        (
            ["--choose-alignment", "--alignment-on", "procedural", "--alignment-samples", "0"],
            "must be an int >= 1",
        ),
    ):
        assert main(["bundle", "no/such/run", "--choose-k", "1", *extra]) == 2
        assert msg in capsys.readouterr().err
    assert main(["bundle", "no/such/run", "--identity-tolerance", "0.003"]) == 2
    assert "identity_tolerance is written to policy.json, which needs choose_k" in (
        capsys.readouterr().err
    )


def test_legacy_gives_back_the_simulator_before_the_switch_and_set_overrides_it():
    from ffan_jax.cli import build_parser
    from ffan_jax.cli import sim_overrides as _sim_overrides
    from ffan_jax.sim import LEGACY_OVERRIDES

    parser = build_parser()
    for cmd in (["sim-sweep"], ["bench", "sim"], ["bench", "data"]):
        assert _sim_overrides(parser.parse_args(cmd)) == {}
        assert _sim_overrides(parser.parse_args([*cmd, "--legacy"])) == LEGACY_OVERRIDES
        got = _sim_overrides(parser.parse_args([*cmd, "--legacy", "--set", "vertical_drag=20"]))
        assert got == {**LEGACY_OVERRIDES, "vertical_drag": 20.0}


def test_bench_data_measures_a_lever_against_the_defaults_in_the_same_call(monkeypatch, capsys):
    import json

    from ffan_jax.data import bench
    from ffan_jax.sim import LEGACY_OVERRIDES

    seen = []

    def fake_run(cfg, workers):  # records what each generator run was asked to do
        seen.append((dict(cfg.sim), workers))
        fast = bool(cfg.sim)
        return {"samples": 10, "wall": 5.0 if fast else 10.0, "bytes": 1000}

    monkeypatch.setattr(bench, "_run", fake_run)
    assert main(["bench", "data", "--json", "--episodes", "2", "--workers", "2"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert seen == [({}, 2), ({}, 1)] and "ratio_vs_defaults" not in row
    seen.clear()
    args = ["bench", "data", "--json", "--episodes", "2", "--workers", "2", "--legacy"]
    assert main([*args, "--set", "speed=1.0"]) == 0
    row = json.loads(capsys.readouterr().out)
    lever = {**LEGACY_OVERRIDES, "speed": 1.0}
    assert seen == [(lever, 2), (lever, 1), ({}, 2)]  # the defaults on as many workers
    assert row["ratio_vs_defaults"] == pytest.approx(2.0)
    assert row["sim"]["speed"] == 1.0 and row["defaults_samples_per_second"] == 1.0


def test_bench_refuses_a_simulator_override_it_would_ignore_or_does_not_know(capsys):
    """Each benchmark takes only its own flags: `--set` on one that has no simulator is a
    one-line usage error, as are an unknown field and a bad count."""
    with pytest.raises(SystemExit) as e:
        main(["bench", "procedural", "--set", "speed=1.0"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments: --set" in err and err.count("\n") == 1
    assert main(["bench", "data", "--set", "no_such_field=1"]) == 2
    assert "numeric ClothConfig field" in capsys.readouterr().err
    assert main(["bench", "data", "--episodes", "0"]) == 2
    assert "episodes must be at least 1" in capsys.readouterr().err


def test_sim_sweep_keeps_its_tasks_in_the_cache_and_a_rerun_resumes(tmp_path, monkeypatch, capsys):
    import json

    monkeypatch.setenv("FFAN_HOME", str(tmp_path / "home"))
    out = str(tmp_path / "sweep.json")
    args = ["sim-sweep", "--actions", "1", "--grid", "8", "--workers", "1", "--out", out]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert f"task shards in {tmp_path / 'home' / 'sweeps'}/sweep-" in err
    assert json.loads(open(out).read())["resumed_tasks"] == 0
    assert main(args) == 0 and json.loads(open(out).read())["resumed_tasks"] == 1
    assert main([*args, "--shards", "none"]) == 0
    assert json.loads(open(out).read())["resumed_tasks"] == 0
    # A shard directory of another sweep is refused with the two hashes, nothing overwritten.
    shards = err.split("task shards in ")[1].split(" ")[0]
    assert main([*args, "--shards", shards, "--seed", "3"]) == 2
    assert "holds a sweep with other settings" in capsys.readouterr().err
