"""Closed-loop evaluation end to end with a test checkpoint, and its error paths."""

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from ffan_jax.data.goals import load_goal_set
from ffan_jax.eval.closed_loop import evaluate
from ffan_jax.eval.report import format_table, merge_results, write_results


def test_end_to_end_one_goal(tiny_ckpt, tiny_goals, tmp_path):
    for method in ("ffan", "ffan-gt", "ffan-gtflow", "ffan-noalign"):
        res = evaluate("hard", tiny_ckpt, method, goals_dir=tiny_goals, workers=1, limit=1)
        assert len(res.rows) == 1
        row = res.rows[0]
        assert np.isfinite(row["particle_mm"]) and np.isfinite(row["aligned_mm"])
        assert row["status"] in ("ok", "noop", "invalid", "diverged")
    paths = write_results(res, str(tmp_path / "out"))
    summary = json.load(open(paths["summary"]))
    assert summary["goals"] == 1 and summary["method"] == "ffan-noalign"
    assert summary["ckpt"] == tiny_ckpt and "policy" in summary
    assert open(paths["csv"]).readline().startswith("goal,")
    assert open(paths["figure"], "rb").read(4) == b"\x89PNG"
    assert "hard" in format_table([summary])


def test_camera_input_runs_the_closed_loop_on_clouds(tiny_ckpt, tiny_goals, tmp_path):
    """`--method ffan-camera` (issue 17): each step the observation and the goal are rendered
    by the top camera and turned into clouds; the metrics stay on the simulator's mesh."""
    res = evaluate("hard", tiny_ckpt, "ffan-camera", goals_dir=tiny_goals, workers=1, limit=2)
    assert len(res.rows) == 2 and res.summary["input"] == "camera"
    assert res.summary["cloud"]["max_points"] == 1000
    for row in res.rows:
        assert np.isfinite(row["particle_mm"]) and np.isfinite(row["aligned_mm"])
        assert row["status"] in ("ok", "noop", "invalid", "diverged")
    assert res.summary["grasp_at"] == "point"  # picks between vertices grasp the cloth there
    # The goal seen by another camera: higher, at another resolution.
    cam = {"height": 0.8, "image_size": 80}
    other = evaluate(
        "hard", tiny_ckpt, "ffan-camera", goals_dir=tiny_goals, workers=1, limit=1, goal_camera=cam
    )
    assert other.summary["goal_camera"] == cam and np.isfinite(other.rows[0]["aligned_mm"])
    assert res.summary["camera_border_px"] == {"goals": {}, "observations": {}}
    # A goal 20 cm aside runs out of the camera's view: a warning, and summary.json names it.
    gs = load_goal_set(os.path.join(tiny_goals, "hard.npz"))
    aside = str(tmp_path / "aside")
    os.makedirs(aside)
    dataclasses.replace(gs, goals=gs.goals + np.float32([0.2, 0.0, 0.0])).save(
        os.path.join(aside, "hard.npz")
    )
    with pytest.warns(UserWarning, match="reaches the camera image's border in 1 goals'"):
        cut = evaluate("hard", tiny_ckpt, "ffan-camera", goals_dir=aside, workers=1, limit=1)
    border = cut.summary["camera_border_px"]
    assert list(border["goals"]) == [str(gs.names[0])] and border["observations"] == {}
    with pytest.raises(ValueError, match="goal_camera is for camera input"):
        evaluate("hard", tiny_ckpt, "ffan", goals_dir=tiny_goals, limit=1, goal_camera=cam)
    with pytest.raises(ValueError, match="unknown goal_camera fields"):
        evaluate(
            "hard",
            tiny_ckpt,
            "ffan-camera",
            goals_dir=tiny_goals,
            limit=1,
            goal_camera={"tilt": 10},
        )


def test_camera_oracle_flow_moves_each_observed_point_by_its_exact_flow(tiny_ckpt, tiny_goals):
    """`ffan-gtflow-camera` (`--method ffan-gtflow --input camera`): the goal given to the policy
    is the observed cloud moved by each point's exact flow (from the mesh states), so the
    policy's flow is that flow and its places are pick + exact flow; it takes no goal camera."""
    from ffan_jax.checkpoints import load_policy
    from ffan_jax.data.camera import surface_flow
    from ffan_jax.data.goals import load_goal_set
    from ffan_jax.eval.closed_loop import CameraViews
    from ffan_jax.sim.cloth import ClothConfig
    from ffan_jax.sim.observe import CloudConfig

    res = evaluate(
        "hard", tiny_ckpt, "ffan-gtflow-camera", goals_dir=tiny_goals, workers=1, limit=1
    )
    assert res.summary["goal_input"] == "exact-flow" and res.summary["policy"]["flow"] == "gt"
    assert np.isfinite(res.rows[0]["aligned_mm"])
    gs = load_goal_set(f"{tiny_goals}/hard.npz")
    views = CameraViews(ClothConfig(grid=gs.grid), CloudConfig())
    (obs, om), (goal, gm) = views.exact_goals(gs.start[:1], gs.goals[:1, 0], gs.grid)
    assert (om == gm).all()
    flow, _ = surface_flow(obs[0, om[0]], gs.start[0], gs.goals[0, 0], gs.grid)
    np.testing.assert_allclose(goal[0, om[0]] - obs[0, om[0]], flow, atol=1e-6)
    policy, params, _ = load_policy(tiny_ckpt, "ffan-gtflow-camera")
    act = policy(params, obs[0], om[0], goal[0], gm[0], jax.random.key(0))
    v = np.asarray(act.pick_vertex)
    for a in np.flatnonzero(np.asarray(act.arms)):
        np.testing.assert_allclose(act.place[a], goal[0, v[a]], atol=1e-6)
    with pytest.raises(ValueError, match="the goal must be"):
        policy(params, obs[0], om[0], goal[0, :-1], gm[0, :-1], jax.random.key(0))
    with pytest.raises(ValueError, match="takes no goal_camera"):
        evaluate(
            "hard",
            tiny_ckpt,
            "ffan-gtflow-camera",
            goals_dir=tiny_goals,
            limit=1,
            goal_camera={"height": 0.8},
        )


def test_camera_policy_bench_times_calls_on_padded_clouds(tiny_ckpt):
    from ffan_jax.eval.bench import bench_camera_policy

    row = bench_camera_policy(ckpt=tiny_ckpt, repeats=2)
    assert row["input"] == "camera" and row["points"] == 1000 and len(row["call_ms_all"]) == 2
    assert all(0 < n <= 1000 for n in row["observed_points"]) and row["call_ms_median"] > 0


def test_multistep_and_pool(tiny_ckpt, tiny_goals):
    res = evaluate("multistep", tiny_ckpt, "ffan", goals_dir=tiny_goals, workers=2)
    assert res.rows[0]["steps"] == res.goals.num_steps[0] >= 2


def test_cli_eval(tiny_ckpt, tiny_goals, tmp_path, capsys):
    from ffan_jax.cli import main

    out = str(tmp_path / "cli")
    rc = main(
        [
            "eval",
            "--set",
            "aligned",
            "--method",
            "ffan",
            "--ckpt",
            tiny_ckpt,
            "--goals-dir",
            tiny_goals,
            "--out",
            out,
            "--workers",
            "1",
            "--limit",
            "1",
        ]
    )
    assert rc == 0
    assert "aligned" in capsys.readouterr().out
    assert os.path.exists(os.path.join(out, "aligned-ffan", "summary.json"))
    # User errors: one line, exit 2.
    assert (
        main(
            [
                "eval",
                "--set",
                "aligned",
                "--ckpt",
                str(tmp_path / "none"),
                "--goals-dir",
                tiny_goals,
                "--out",
                out,
            ]
        )
        == 2
    )
    assert "not found" in capsys.readouterr().err


def test_bad_checkpoints_and_sets(tiny_ckpt, tiny_goals, tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        evaluate("hard", str(tmp_path / "missing"), goals_dir=tiny_goals)
    with pytest.raises(ValueError, match="unknown goal set"):
        evaluate("impossible", tiny_ckpt, goals_dir=tiny_goals)
    with pytest.raises(ValueError, match="unknown method"):
        evaluate("hard", tiny_ckpt, "magic", goals_dir=tiny_goals)
    with pytest.raises(FileNotFoundError, match="goal set"):
        evaluate("easy", tiny_ckpt, goals_dir=tiny_goals)
    # A checkpoint for another cloth size is refused, naming both sizes.
    with pytest.raises(ValueError, match="10x10 cloth but goal set hard is 25x25"):
        evaluate("hard", tiny_ckpt, goals_dir="datasets/goals", workers=1, limit=1)
    # A checkpoint without its PickNet stage.
    half = str(tmp_path / "half")
    shutil.copytree(os.path.join(tiny_ckpt, "flownet"), os.path.join(half, "flownet"))
    with pytest.raises(FileNotFoundError, match="picknet"):
        evaluate("hard", half, goals_dir=tiny_goals)


def test_bundle_keeps_only_the_final_step_and_evaluates_the_same(tiny_ckpt, tiny_goals, tmp_path):
    from ffan_jax.train.bundle import bundle_run

    out = str(tmp_path / "bundle")
    steps = bundle_run(tiny_ckpt, out)
    for stage, step in steps.items():
        assert os.listdir(os.path.join(out, stage, "checkpoints")) == [str(step)]
        assert os.path.exists(os.path.join(out, stage, "config.json"))
    a = evaluate("aligned", tiny_ckpt, "ffan-noalign", goals_dir=tiny_goals, workers=1, limit=1)
    b = evaluate("aligned", out, "ffan-noalign", goals_dir=tiny_goals, workers=1, limit=1)
    np.testing.assert_array_equal(a.achieved, b.achieved)
    # Parameters only: no optimizer state in the bundle.
    step = steps["flownet"]
    assert sorted(os.listdir(os.path.join(out, "flownet", "checkpoints", str(step)))) == [
        "_CHECKPOINT_METADATA",
        "params",
    ] or "state" not in os.listdir(os.path.join(out, "flownet", "checkpoints", str(step)))
    with pytest.raises(FileNotFoundError, match="no trained run"):
        bundle_run(str(tmp_path / "nothing"), str(tmp_path / "b2"))


def test_choose_iterations_takes_the_lowest_mean_validation_error():
    from ffan_jax.train.flow_eval import choose_iterations

    def row(rot, k, err):
        return {"val_goals_rotated": rot, "iterations": k, "flow_error_mm": err, "samples": 5}

    rows = [row(False, 1, 40.0), row(True, 1, 70.0), row(False, 3, 45.0), row(True, 3, 60.0)]
    policy = choose_iterations(rows)
    assert policy["iterations"] == 3  # means 55.0 against 52.5
    assert "K = 1: 55.00 mm" in policy["_why"] and policy["_validation"] == rows
    assert choose_iterations(rows[:2])["iterations"] == 1
    with pytest.raises(ValueError, match="aligned and one rotated"):
        choose_iterations(rows[:3])


def test_choose_iterations_on_aligned_goals_alone_and_choose_alignment():
    from ffan_jax.train.flow_eval import choose_alignment, choose_iterations

    def row(rot, k, err):
        return {"val_goals_rotated": rot, "iterations": k, "flow_error_mm": err, "samples": 5}

    rows = [row(False, 1, 40.0), row(True, 1, 70.0), row(False, 3, 45.0), row(True, 3, 60.0)]
    assert choose_iterations(rows)["iterations"] == 3
    # A FlowNet trained on aligned goals is chosen on them alone.
    assert choose_iterations(rows, aligned_only=True)["iterations"] == 1

    def arow(fp, sr, within, med):
        return {
            "first_pass": fp,
            "shape_rounds": sr,
            "within2_pct": within,
            "median_deg": med,
            "samples": 9,
        }

    arows = [
        arow("flow", 0, 10.0, 30.0),
        arow("search", 0, 60.0, 1.5),
        arow("search", 2, 60.0, 0.4),
    ]
    got = choose_alignment(arows)
    assert (got["first_pass"], got["shape_rounds"]) == ("search", 2)  # the tie broken by median
    assert got["_validation_alignment"] == arows and "60.0% within" in got["_why_alignment"]
    arows[2]["median_deg"] = 1.5
    assert choose_alignment(arows)["shape_rounds"] == 0  # a full tie: the cheaper candidate
    with pytest.raises(ValueError):
        choose_alignment([])


def test_choose_iterations_chooses_the_flow_average_with_k():
    from ffan_jax.train.flow_eval import choose_iterations, validation_flow_error

    def row(rot, k, err, avg=None):
        r = {"val_goals_rotated": rot, "iterations": k, "flow_error_mm": err, "samples": 5}
        return r if avg is None else {**r, "flow_average": avg}

    rows = [row(False, 1, 40.0), row(False, 3, 45.0), row(False, 1, 38.0, "mesh")]
    rows += [row(False, 3, 37.0, "half-turn")]
    got = choose_iterations(rows, aligned_only=True)
    assert (got["iterations"], got["flow_average"]) == (3, "half-turn")
    assert "K = 1, flow averaged (mesh): 38.00 mm" in got["_why"]
    assert got["_why"].startswith("K and flow average chosen")
    rows[3]["flow_error_mm"] = 38.0  # a tie with (mesh, 1): the fewer FlowNet passes
    assert choose_iterations(rows, aligned_only=True)["flow_average"] == "mesh"
    rows[2]["flow_error_mm"] = 40.0
    rows[3]["flow_error_mm"] = 41.0
    none = choose_iterations(rows, aligned_only=True)  # a tie of none and mesh at K = 1
    assert none["iterations"] == 1 and "flow_average" not in none
    with pytest.raises(ValueError, match="unknown flow averages"):
        validation_flow_error("unused", [1], averages=("quarter",))
    from ffan_jax.train.goal_eval import goal_set_flow_error

    with pytest.raises(ValueError, match="unknown flow_average"):
        goal_set_flow_error("unused", [1], flow_average="quarter")


def test_bundle_in_place_rechooses_only_the_policy(tiny_ckpt, tiny_goals, tmp_path):
    import json

    from ffan_jax.train.bundle import bundle_run
    from ffan_jax.train.flow_eval import validation_flow_error

    out = str(tmp_path / "bundle")
    bundle_run(tiny_ckpt, out, choose_k=[1])

    def files():
        return {
            os.path.relpath(os.path.join(d, f), out): open(os.path.join(d, f), "rb").read()
            for d, _, fs in os.walk(out)
            for f in fs
            if f != "policy.json"
        }

    before = files()
    bundle_run(out, out, choose_k=[1, 2], choose_flow_average=True)
    assert files() == before  # parameters, configs and bundle.json untouched
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    rows = validation_flow_error(
        os.path.join(out, "flownet"), [1, 2], averages=("none", "half-turn", "mesh")
    )
    assert len(policy["_validation"]) == 12 and policy["_validation"] == rows
    with open(os.path.join(out, "flownet", "config.json")) as f:
        rotated = json.load(f)["flownet"].get("augment", {}).get("rotate", False)
    mean = {}
    for r in rows:
        if r["val_goals_rotated"] and not rotated:
            continue  # a FlowNet trained on aligned goals is chosen on them alone
        c = (r.get("flow_average", "none"), r["iterations"])
        mean.setdefault(c, []).append(r["flow_error_mm"])
    best = min(mean, key=lambda c: np.mean(mean[c]))
    assert (policy.get("flow_average", "none"), policy["iterations"]) == best
    res = evaluate("aligned", out, "ffan-noalign", goals_dir=tiny_goals, workers=1, limit=1)
    assert res.summary["policy"]["flow_average"] == policy.get("flow_average", "none")
    with pytest.raises(ValueError, match="needs choose_k"):
        bundle_run(out, out)
    # identity_tolerance is written as given (not chosen), reaches the policy, and is checked
    bundle_run(out, out, choose_k=[1], identity_tolerance=0.003)
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    assert policy["identity_tolerance"] == 0.003 and "_why_identity_tolerance" in policy
    res = evaluate("aligned", out, "ffan-gt", goals_dir=tiny_goals, workers=1, limit=1)
    assert res.summary["policy"]["identity_tolerance"] == 0.003
    for bad, msg in (
        ({"identity_tolerance": -1.0}, ">= 0"),
        ({"choose_k": None}, "needs choose_k"),
    ):
        with pytest.raises(ValueError, match=msg):
            bundle_run(out, out, **{"choose_k": [1], "identity_tolerance": 0.003, **bad})
    # the pick settings likewise: written as given, reaching the policy, and checked first
    bundle_run(out, out, choose_k=[1], pick_average="mesh", pick_combine="best")
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    assert (policy["pick_average"], policy["pick_combine"]) == ("mesh", "best")
    assert policy["_why_picks"].startswith("pick_average 'mesh', pick_combine 'best':")
    res = evaluate("aligned", out, "ffan-noalign", goals_dir=tiny_goals, workers=1, limit=1)
    assert (res.summary["policy"]["pick_average"], res.summary["policy"]["pick_combine"]) == (
        "mesh",
        "best",
    )
    for bad, msg in (({"pick_combine": "max"}, "pick_combine"), ({"choose_k": None}, "choose_k")):
        with pytest.raises(ValueError, match=msg):
            bundle_run(out, out, **{"choose_k": [1], "pick_average": "mesh", **bad})


def test_bundle_chooses_the_alignment_on_validation(tiny_ckpt, tiny_goals, tmp_path, monkeypatch):
    import json

    from ffan_jax.train import flow_eval
    from ffan_jax.train.bundle import bundle_run
    from ffan_jax.train.flow_eval import validation_alignment

    # Two of the candidates, one per first pass (one flow pass; the search with the edges
    # placement and static-part shape rounds), to keep the test short; the bundle looks the
    # list up at call time.
    full = flow_eval.ALIGNMENT_CANDIDATES
    assert {"first_pass": "search", "shape_rounds": 2, "search_place": "edges"} in full
    subset = (full[0], full[-1])
    monkeypatch.setattr(flow_eval, "ALIGNMENT_CANDIDATES", subset)
    out = str(tmp_path / "bundle")
    bundle_run(tiny_ckpt, out, choose_k=[1], choose_alignment_too=True)
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    rows = validation_alignment(os.path.join(tiny_ckpt, "flownet"), 1)
    assert len(rows) == len(subset) and all(r["samples"] > 0 for r in rows)
    assert policy["_validation_alignment"] == rows  # deterministic: the same keys and data
    best = max(rows, key=lambda r: (r["within2_pct"], -r["median_deg"]))
    assert policy["first_pass"] == best["first_pass"]
    assert policy.get("search_top", 1) == best.get("search_top", 1)
    assert policy.get("search_place", "centroid") == best.get("search_place", "centroid")
    assert policy.get("shape_static", 0.0) == best.get("shape_static", 0.0)
    res = evaluate("hard", out, "ffan", goals_dir=tiny_goals, workers=1, limit=1)
    assert res.summary["policy"]["first_pass"] == policy["first_pass"]
    assert res.summary["policy"]["shape_rounds"] == policy["shape_rounds"]
    assert res.summary["policy"]["search_place"] == policy.get("search_place", "centroid")
    assert res.summary["policy"]["shape_static"] == policy.get("shape_static", 0.0)


def test_alignment_chosen_on_procedural_folds(tiny_ckpt, tmp_path, monkeypatch):
    import json

    from ffan_jax.train import flow_eval
    from ffan_jax.train.bundle import bundle_run
    from ffan_jax.train.flow_eval import validation_alignment

    full = flow_eval.ALIGNMENT_CANDIDATES
    monkeypatch.setattr(flow_eval, "ALIGNMENT_CANDIDATES", (full[0], full[-1]))
    run = os.path.join(tiny_ckpt, "flownet")
    rows = validation_alignment(run, 1, source="procedural", samples=5, batch_size=2)
    assert [r["samples"] for r in rows] == [5, 5]  # 3 batches of 2, the last one padded
    assert all(r["source"] == "procedural" for r in rows)
    assert rows == validation_alignment(run, 1, source="procedural", samples=5, batch_size=2)
    # Other folds than the validation split's: another recovered-angle distribution.
    val = validation_alignment(run, 1, max_samples=5)
    assert all("source" not in r for r in val)
    assert [r["median_deg"] for r in val] != [r["median_deg"] for r in rows]
    out = str(tmp_path / "bundle")

    def on_procedural(samples):
        return bundle_run(
            tiny_ckpt,
            out,
            choose_k=[1],
            choose_alignment_too=True,
            alignment_source="procedural",
            alignment_samples=samples,
        )

    on_procedural(5)
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    assert "procedural folds" in policy["_why_alignment"]
    assert [r["samples"] for r in policy["_validation_alignment"]] == [5, 5]
    with pytest.raises(ValueError, match="unknown alignment source"):
        validation_alignment(run, 1, source="goals")
    with pytest.raises(ValueError, match="not with procedural"):
        validation_alignment(run, 1, source="procedural", max_episode_step=0)
    with pytest.raises(ValueError, match="samples must be"):
        validation_alignment(run, 1, source="procedural", samples=0)
    with pytest.raises(ValueError, match="need choose_alignment_too"):
        bundle_run(tiny_ckpt, out, choose_k=[1], alignment_source="procedural")
    with pytest.raises(ValueError, match="alignment_samples must be"):  # before any work
        on_procedural(0)


def test_bundle_chooses_k_and_drops_a_stale_policy(tiny_ckpt, tiny_goals, tmp_path):
    import json

    from ffan_jax.train.bundle import bundle_run
    from ffan_jax.train.flow_eval import validation_flow_error

    out = str(tmp_path / "bundle")
    bundle_run(tiny_ckpt, out, choose_k=[1, 2])
    with open(os.path.join(out, "policy.json")) as f:
        policy = json.load(f)
    rows = validation_flow_error(os.path.join(tiny_ckpt, "flownet"), [1, 2])
    mean = {k: np.mean([r["flow_error_mm"] for r in rows if r["iterations"] == k]) for k in (1, 2)}
    assert policy["iterations"] == min(mean, key=mean.get)
    # The evaluation picks the chosen K up from the bundle.
    res = evaluate("aligned", out, "ffan-noalign", goals_dir=tiny_goals, workers=1, limit=1)
    assert res.summary["policy"]["iterations"] == policy["iterations"]
    # Re-bundling without choosing K removes the policy validated for the old checkpoint.
    bundle_run(tiny_ckpt, out)
    assert not os.path.exists(os.path.join(out, "policy.json"))
    # A run that cannot be bundled leaves the existing bundle as it was.
    bundle_run(tiny_ckpt, out, choose_k=[1])
    half = tmp_path / "half"
    (half / "flownet").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="config.json"):
        bundle_run(str(half), out, choose_k=[1])
    assert os.path.exists(os.path.join(out, "policy.json"))
    assert os.listdir(os.path.join(out, "flownet", "checkpoints"))


def test_ffn_bundle_evaluates_the_same(tiny_ffn_ckpt, tiny_goals, tmp_path):
    from ffan_jax.train.bundle import bundle_run

    out = str(tmp_path / "ffn-bundle")
    assert set(bundle_run(tiny_ffn_ckpt, out)) == {"ffn_flownet", "ffn_picknet"}
    a = evaluate("aligned", tiny_ffn_ckpt, "ffn", goals_dir=tiny_goals, workers=1, limit=1)
    b = evaluate("aligned", out, "ffn", goals_dir=tiny_goals, workers=1, limit=1)
    np.testing.assert_array_equal(a.achieved, b.achieved)


def test_checkpoint_policy_json_sets_defaults(tiny_ckpt, tmp_path):
    from ffan_jax.checkpoints import load_policy

    d = str(tmp_path / "withpolicy")
    shutil.copytree(tiny_ckpt, d)
    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump({"_why": "test", "iterations": 2}, f)
    assert load_policy(d)[2]["policy"]["iterations"] == 2
    assert load_policy(d, iterations=4)[2]["policy"]["iterations"] == 4
    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump({"magic": 1}, f)
    with pytest.raises(ValueError, match="unknown policy fields"):
        load_policy(d)
    # `bundled_policy`, which load_policy and the tools read it through.
    from ffan_jax.checkpoints import bundled_policy

    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump({"_why": "test", "flow_average": "quarter"}, f)
    with pytest.raises(ValueError, match="unknown flow_average 'quarter'"):
        bundled_policy(d)
    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump({"_why": "test", "pick_average": "quarter"}, f)
    with pytest.raises(ValueError, match="unknown pick_average 'quarter'"):
        bundled_policy(d)
    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump({"_why": "test", "flow_average": "mesh", "iterations": 1}, f)
    assert bundled_policy(d) == {"flow_average": "mesh", "iterations": 1}
    assert bundled_policy(tiny_ckpt) == {}  # no policy.json
    with open(os.path.join(d, "policy.json"), "w") as f:
        f.write('{"iterations": 1,')  # a file cut short
    with pytest.raises(ValueError, match="policy.json: not a JSON object of policy settings"):
        bundled_policy(d)
    # camera_policy.json, read the same way with the camera policy's fields.
    from ffan_jax.checkpoints import camera_policy_settings

    path = os.path.join(d, "camera_policy.json")
    with open(path, "w") as f:
        json.dump({"_why": "test", "search_points": 64, "first_pass": "search"}, f)
    assert camera_policy_settings(d) == {"search_points": 64, "first_pass": "search"}
    for bad, match in (
        ({"shape_static": 0.01}, "unknown camera policy fields"),
        ({"pick_average": "quarter"}, "unknown pick_average 'quarter'"),
        ([1, 2], "not a JSON object of camera policy settings"),
    ):
        with open(path, "w") as f:
            json.dump(bad, f)
        with pytest.raises(ValueError, match=match):
            camera_policy_settings(d)


def test_flow_validation_tool_runs_for_each_k(tiny_ckpt, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "eval_flownet_val", "experiments/tools/eval_flownet_val.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(os.path.join(tiny_ckpt, "flownet"), [1, 2])  # the tool prints rows
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["val_goals_rotated"], r["iterations"]) for r in rows] == [
        (False, 1),
        (False, 2),
        (True, 1),
        (True, 2),
    ]
    assert all(np.isfinite(r["flow_error_mm"]) and r["samples"] > 0 for r in rows)


def test_compare_runs_tool_finds_a_changed_shard_and_parameter(tiny_ckpt, tiny_data, tmp_path):
    """experiments/tools/compare_runs.py: copies compare identical; one moved value is found."""
    import glob
    import importlib.util

    import jax
    from flax import nnx

    from ffan_jax.checkpoints import load_trained, save_params
    from ffan_jax.data.shards import read_shard, write_shard

    spec = importlib.util.spec_from_file_location(
        "compare_runs", "experiments/tools/compare_runs.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    copy = str(tmp_path / "data")
    shutil.copytree(tiny_data, copy)
    assert all(r["identical"] == r["arrays"] > 0 for r in mod.compare_data(tiny_data, copy))
    path = sorted(glob.glob(os.path.join(copy, "train-*.npz")))[0]
    arrays, meta = read_shard(path)
    arrays["obs"] = arrays["obs"].copy()
    arrays["obs"][0, 0, 0] += 1e-3
    write_shard(path, arrays, meta)
    changed = [r for r in mod.compare_data(tiny_data, copy) if r["identical"] < r["arrays"]]
    assert [r["shard"] for r in changed] == [os.path.basename(path)]
    assert changed[0]["identical"] == changed[0]["arrays"] - 1
    assert changed[0]["max_abs_diff"] == pytest.approx(1e-3, rel=1e-3)

    same = mod.compare_runs(tiny_ckpt, tiny_ckpt, ["flownet", "picknet"])
    assert [r["stage"] for r in same] == ["flownet", "picknet"]
    assert all(r["identical"] == r["arrays"] > 0 and r["max_abs_diff"] == 0.0 for r in same)
    other = str(tmp_path / "run")
    model, _ = load_trained(os.path.join(tiny_ckpt, "flownet"), "flownet")
    params = nnx.split(model)[1]
    leaves, tree = jax.tree.flatten(params)
    leaves[0] = leaves[0] + 0.5
    os.makedirs(os.path.join(other, "flownet"))
    shutil.copy2(os.path.join(tiny_ckpt, "flownet", "config.json"), os.path.join(other, "flownet"))
    save_params(os.path.join(other, "flownet"), 6, jax.tree.unflatten(tree, leaves))
    (row,) = mod.compare_runs(tiny_ckpt, other, ["flownet"])
    assert row["identical"] == row["arrays"] - 1
    assert row["max_abs_diff"] == pytest.approx(0.5, rel=1e-5)
    assert mod.compare_runs(tiny_ckpt, other, ["picknet"])[0]["missing"] == [other]
    # The command: exit 0 only when all is identical; a wrong directory is one clear line.
    assert mod.main(["--runs", tiny_ckpt, tiny_ckpt, "--stages", "flownet"]) == 0
    assert mod.main(["--runs", tiny_ckpt, other, "--stages", "flownet"]) == 1
    assert mod.main(["--data", tiny_data, copy]) == 1
    with pytest.raises(SystemExit, match="no run or bundle directory"):
        mod.main(["--runs", tiny_ckpt, str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="no shards"):
        mod.main(["--data", tiny_data, str(tmp_path)])


def test_sharded_evaluation_merges_to_the_whole(tiny_ckpt, tiny_goals, tmp_path):
    from ffan_jax.cli import main

    common = ["eval", "--set", "aligned", "--method", "ffan", "--ckpt", tiny_ckpt]
    common += ["--goals-dir", tiny_goals, "--workers", "1"]
    whole, split = str(tmp_path / "whole"), str(tmp_path / "split")
    assert main([*common, "--out", whole]) == 0
    for k in range(2):
        assert main([*common, "--out", split, "--shard-index", str(k), "--num-shards", "2"]) == 0
    assert main(["eval-merge", os.path.join(split, "aligned-ffan"), "--goals-dir", tiny_goals]) == 0
    a = json.load(open(os.path.join(whole, "aligned-ffan", "summary.json")))
    b = json.load(open(os.path.join(split, "aligned-ffan", "summary.json")))
    assert a["goals"] == b["goals"] == 2
    for k in ("particle_mm", "aligned_mm", "no_action_aligned_mm"):
        assert a[k] == pytest.approx(b[k])
    assert (
        main(["eval", *common[1:], "--out", split, "--shard-index", "2", "--num-shards", "2"]) == 2
    )
    assert main(["eval-merge", str(tmp_path / "none")]) == 2
    # A missing part is refused, never merged into a partial result.
    import shutil

    shutil.rmtree(os.path.join(split, "aligned-ffan", "shard-1-of-2"))
    with pytest.raises(ValueError, match="need shards 0..1"):
        merge_results(
            [os.path.join(split, "aligned-ffan", "shard-0-of-2")], str(tmp_path / "m"), tiny_goals
        )


def test_align_flownet_starts_from_flownet_is_bundled_and_runs_the_first_pass(
    tiny_ckpt, tiny_data, tiny_goals, tmp_path
):
    """The second FlowNet stage: started from the trained flownet (not a fresh init), carried by
    the bundle, and used by the policy's alignment alone. Also `reuse_stage`, which put the
    finished stages into the run, and its refusals."""
    import jax
    from flax import nnx

    from ffan_jax.checkpoints import load_policy, load_trained
    from ffan_jax.config import apply_overrides, load_config
    from ffan_jax.data.goals import load_goal_set
    from ffan_jax.data.loader import single_graph
    from ffan_jax.sim.folds import flat_cloth_edges
    from ffan_jax.train.bundle import bundle_run
    from ffan_jax.train.runs import reuse_stage
    from ffan_jax.train.trainer import train_stage

    cfg = apply_overrides(load_config("test"), ["flownet.steps=6", "picknet.steps=4"])
    cfg["data"]["dir"] = tiny_data
    aug = {"rotate": True, "max_angle_deg": 10.0, "max_translation": 0.03, "relabel": False}
    cfg["align_flownet"] = {
        **cfg["flownet"],
        "init": "flownet",
        "steps": 3,
        "lr": 0.0,
        "augment": aug,
    }
    run = tmp_path / "run"
    for stage in ("flownet", "picknet"):
        assert reuse_stage(os.path.join(tiny_ckpt, stage), cfg, str(run / stage), stage) > 0
    # A reused stage is finished: resuming it trains nothing.
    got = train_stage(cfg, str(run / "flownet"), "flownet", resume=True, progress=False)
    assert got == {"reused_step": 6}
    train_stage(
        cfg,
        str(run / "align_flownet"),
        "align_flownet",
        init_dir=str(run / "flownet"),
        progress=False,
    )

    def leaves(d, stage):
        return [np.asarray(x) for x in jax.tree.leaves(nnx.state(load_trained(d, stage)[0]))]

    # At lr 0 the stage ends where it started: the trained flownet's parameters.
    for a, b in zip(
        leaves(str(run / "flownet"), "flownet"),
        leaves(str(run / "align_flownet"), "align_flownet"),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    out = str(tmp_path / "bundle")
    assert set(bundle_run(str(run), out)) == {"flownet", "picknet", "align_flownet"}
    policy, params, info = load_policy(out)
    assert info["align_flownet"] and set(params) == {"flownet", "picknet", "align_flownet"}
    # The alignment FlowNet sets the first pass alone: spoiling it moves the estimated rotation
    # but not the no-alignment flow.
    hard = load_goal_set(os.path.join(tiny_goals, "hard.npz"))
    start = np.asarray(hard.start[0], np.float32)
    goal = np.asarray(hard.final_goals[0], np.float32)
    graph = single_graph(flat_cloth_edges(10), len(start))
    spoilt = {**params, "align_flownet": jax.tree.map(lambda x: x * 3.0, params["align_flownet"])}
    run_policy = jax.jit(policy)
    a = run_policy(params, start, goal, graph, jax.random.key(0))
    b = run_policy(spoilt, start, goal, graph, jax.random.key(0))
    assert not np.allclose(np.asarray(a.rotation), np.asarray(b.rotation))
    noalign, nparams, _ = load_policy(out, "ffan-noalign")
    spoilt_n = {**nparams, "align_flownet": spoilt["align_flownet"]}
    c = jax.jit(noalign)(nparams, start, goal, graph, jax.random.key(0))
    d = jax.jit(noalign)(spoilt_n, start, goal, graph, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(c.flow), np.asarray(d.flow))
    with pytest.raises(ValueError, match="align_flownet, or neither"):
        run_policy({k: params[k] for k in ("flownet", "picknet")}, start, goal, graph, None)
    # Adding stages to a bundle of another flownet: the align_flownet alone is refused (it
    # started from another flownet); with its own flownet, added in the same call, it is not.
    from ffan_jax.train.bundle import add_stages

    theirs = str(tmp_path / "theirs")
    shutil.copytree(out, theirs)
    path = os.path.join(theirs, "flownet", "config.json")
    with open(path) as f:
        their_cfg = json.load(f)
    their_cfg["flownet"]["lr"] = 0.123
    with open(path, "w") as f:
        json.dump(their_cfg, f)
    with pytest.raises(ValueError, match="started from another flownet than the bundle's"):
        add_stages(str(run), theirs, ["align_flownet"])
    assert add_stages(str(run), theirs, ["flownet", "align_flownet"]) == {
        "flownet": 6,
        "align_flownet": 3,
    }
    # A run's stage bundled under another stage's name: the bundle's flownet is then the model
    # align_flownet trained, loaded as flownet, and bundle.json names its source.
    renamed = str(tmp_path / "renamed")
    shutil.copytree(out, renamed)
    assert add_stages(str(run), renamed, ["align_flownet=flownet"]) == {"flownet": 3}
    got = leaves(os.path.join(renamed, "flownet"), "flownet")
    want = leaves(os.path.join(str(run), "align_flownet"), "align_flownet")
    assert len(got) == len(want) and all((x == y).all() for x, y in zip(got, want, strict=True))
    with open(os.path.join(renamed, "flownet", "config.json")) as f:
        copied = json.load(f)
    assert copied["flownet"] == copied["align_flownet"] and copied["flownet"]["steps"] == 3
    with open(os.path.join(renamed, "bundle.json")) as f:
        assert json.load(f)["added"]["flownet"]["stage"] == "align_flownet"
    with pytest.raises(ValueError, match="must both be FlowNet stages or both PickNet"):
        add_stages(str(run), renamed, ["align_flownet=picknet"])
    with pytest.raises(ValueError, match="bad stage 'align_flownet=nothing'"):
        add_stages(str(run), renamed, ["align_flownet=nothing"])
    # Re-bundling a run without it drops the old bundle's align_flownet.
    bundle_run(tiny_ckpt, out)
    assert not os.path.exists(os.path.join(out, "align_flownet"))
    # Refusals: another stage config (both hashes named), an unfinished stage, another model.
    other = apply_overrides(cfg, ["flownet.lr=0.5"])
    hashes = r"another flownet config \(hash [0-9a-f]{12}, this config's is [0-9a-f]{12}"
    with pytest.raises(ValueError, match=hashes):
        reuse_stage(os.path.join(tiny_ckpt, "flownet"), other, str(tmp_path / "r2"), "flownet")
    part = str(tmp_path / "part" / "flownet")
    train_stage(cfg, part, "flownet", stop_after=2, progress=False)
    with pytest.raises(ValueError, match=r"not a finished flownet stage \(step 2 of 6\)"):
        reuse_stage(part, cfg, str(tmp_path / "r3"), "flownet")
    wide = json.loads(json.dumps(cfg))
    wide["align_flownet"]["model"] = {**cfg["flownet"]["model"], "width": 8}
    with pytest.raises(ValueError, match="must equal flownet.model"):
        train_stage(
            wide,
            str(tmp_path / "w" / "align_flownet"),
            "align_flownet",
            init_dir=str(run / "flownet"),
            progress=False,
        )


def test_alignment_floor_separates_the_committed_aligned_and_turned_goals():
    """The bundle's `identity_tolerance` (3 mm) rests on this: RANSAC on the ground-truth
    correspondence moves every committed aligned goal by less (a simulated fold's own drag),
    and every hard goal by more (`experiments/tools/alignment_floor.py`)."""
    import importlib.util

    from ffan_jax.checkpoints import bundled_policy

    spec = importlib.util.spec_from_file_location(
        "alignment_floor", "experiments/tools/alignment_floor.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tol = bundled_policy("checkpoints/ffan")["identity_tolerance"]
    names, turns, aligned = mod.set_shifts("datasets/goals", "aligned")
    assert len(names) == 40 and (turns == 0).all()
    assert 0.0 < aligned.min() and aligned.max() < tol, aligned.max()
    _, _, hard = mod.set_shifts("datasets/goals", "hard")
    assert hard.min() > 2 * tol, hard.min()


def test_validation_goals_tool_makes_goal_sets_of_a_split_and_of_procedural_folds(
    tiny_data, tmp_path, monkeypatch, capsys
):
    """experiments/tools/validation_goals.py: a split's samples become one-action goals (the
    observation the start, the next state the goal, the sample's picks the script); --steps
    keeps those steps; procedural goals start flat and are one fold away."""
    import importlib.util
    import sys

    from ffan_jax.data.goals import load_goal_set
    from ffan_jax.data.loader import load_split
    from ffan_jax.sim.folds import flat_cloth

    spec = importlib.util.spec_from_file_location(
        "validation_goals", "experiments/tools/validation_goals.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def run(*argv):
        monkeypatch.setattr(sys, "argv", ["validation_goals.py", *argv])
        mod.main()
        return load_goal_set(os.path.join(argv[argv.index("--out") + 1], "aligned.npz"))

    val = load_split(tiny_data, "val").arrays
    gs = run(tiny_data, "--out", str(tmp_path / "all"), "--splits", "val", "--steps", "all")
    assert len(gs.names) == len(val["obs"]) and gs.grid == 10
    np.testing.assert_allclose(gs.start, val["obs"], atol=1e-6)
    np.testing.assert_allclose(gs.final_goals, val["goal"], atol=1e-6)
    np.testing.assert_array_equal(gs.pick_vertex[:, 0] >= 0, val["arms"])
    first = run(tiny_data, "--out", str(tmp_path / "first"), "--splits", "val")
    assert len(first.names) == int((val["step"] == 0).sum()) > 0
    assert all(n.endswith("-step0") for n in first.names)
    with pytest.raises(SystemExit, match="no samples"):
        run(tiny_data, "--out", str(tmp_path / "none"), "--splits", "val", "--steps", "9")
    with pytest.raises(SystemExit, match="comma-separated integers"):
        run(tiny_data, "--out", str(tmp_path / "bad"), "--splits", "val", "--steps", "first")

    proc = run("--out", str(tmp_path / "proc"), "--procedural", "5")
    assert len(proc.names) == 5 and proc.grid == 25
    np.testing.assert_array_equal(proc.start, np.broadcast_to(flat_cloth(25), proc.start.shape))
    assert (np.abs(proc.final_goals - proc.start).max(axis=(1, 2)) > 0.01).all()
    assert (proc.pick_vertex[:, 0, 0] >= 0).all()  # every fold has its grasp
    capsys.readouterr()


def test_pick_replay_tool_replays_each_candidate_pick(
    tiny_ckpt, tiny_data, tmp_path, monkeypatch, capsys
):
    """experiments/tools/pick_replay.py: the corner patches are the vertices within `patch`
    cells of each corner; every candidate replaces the recorded arm nearest it, places at its
    vertex's goal position; the recorded action replayed from the observation lands near the
    goal; bad arguments are refused."""
    import importlib.util
    import sys

    from ffan_jax.data.loader import load_split

    spec = importlib.util.spec_from_file_location("pick_replay", "experiments/tools/pick_replay.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    g = 10
    assert sorted(mod.corner_candidates(g, 0).values()) == [0, g - 1, (g - 1) * g, g * g - 1]
    patch = mod.corner_candidates(g, 2)
    rc = np.array([divmod(v, g) for v in patch.values()])
    assert len(set(patch.values())) == 36
    assert (np.minimum(rc, g - 1 - rc) <= 2).all()

    val = load_split(tiny_data, "val").arrays
    i = int(np.flatnonzero(np.asarray(val["pick_vertex"])[:, 0] >= 0)[0])
    obs, goal = (np.asarray(val[k][i], np.float64) for k in ("obs", "goal"))
    pv = np.array([5, -1])  # one arm at vertex 5
    hyps = mod._hypotheses(
        obs, goal, pv, np.stack([obs[5], np.full(3, np.nan)]), np.zeros((2, 3)), {"c": 0}
    )
    np.testing.assert_array_equal(hyps["label"][1][0], goal[5])
    np.testing.assert_array_equal(hyps["c"][0][0], obs[0])  # the only arm replaced
    np.testing.assert_array_equal(hyps["c"][1][0], goal[0])
    assert np.isnan(hyps["c"][0][1]).all()
    two = mod._hypotheses(obs, goal, np.array([5, 90]), obs[[5, 90]], goal[[5, 90]], {"c": 99})
    np.testing.assert_array_equal(two["c"][0], obs[[5, 99]])  # 99 is nearest arm 2's 90

    out = tmp_path / "rows.json"
    argv = [tiny_ckpt, tiny_data, "--limit", "2", "--workers", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", ["pick_replay.py", *argv])
    mod.main()
    printed = capsys.readouterr().out
    saved = json.loads(out.read_text())
    assert saved["split"] == "val" and saved["patch"] == 0 and len(saved["rows"]) == 2
    for r in saved["rows"]:
        assert {"recorded", "label", "picknet", "policy", "corner:0"} <= set(r["mm"])
        assert set(r["far"]) == {
            "corner:0",
            "corner:1",
            "corner:2",
            "corner:3",
            "picknet",
            "policy",
        }
        if r["step"] == 0:  # from the flat cloth the replay repeats the generator's action
            assert r["mm"]["recorded"] < 2.0, r["mm"]
    summary = json.loads(printed.splitlines()[0])
    assert summary["samples"] == 2 and 0.0 <= summary["goal_tells_corner"] <= 1.0
    # The saved rows summarise to the same figures without a replay.
    argv = ["pick_replay.py", "--from-rows", str(out), tiny_data]
    monkeypatch.setattr(sys, "argv", argv)
    mod.main()
    assert capsys.readouterr().out == printed
    assert not os.path.exists(f"{out}.partial.jsonl")  # removed once the rows are written
    # A run stopped part-way resumes from its partial file: the replay recorded there (here a
    # marked value) is not run again, and a line torn by the kill is dropped.
    header = {"split": "val", "patch": 0, "samples": 2, "data_dir": tiny_data}
    header["ckpt"] = os.path.abspath(tiny_ckpt)
    done = {"i": 0, "name": "corner:1", "mm": 123.0, "note": None}
    with open(f"{out}.partial.jsonl", "w") as f:
        f.write(json.dumps(header) + "\n" + json.dumps(done) + '\n{"i": 1, "na')
    run = [tiny_ckpt, tiny_data, "--limit", "2", "--workers", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", ["pick_replay.py", *run])
    mod.main()
    capsys.readouterr()
    again = json.loads(out.read_text())["rows"]
    assert again[0]["mm"]["corner:1"] == 123.0
    assert again[0]["mm"]["label"] == saved["rows"][0]["mm"]["label"]
    assert again[1]["mm"] == saved["rows"][1]["mm"]
    with open(f"{out}.partial.jsonl", "w") as f:  # another run's partial file is refused
        f.write(json.dumps({**header, "patch": 2}) + "\n")
    with pytest.raises(SystemExit, match="differs in patch"):
        mod.main()
    bad = tmp_path / "bad.json"
    bad.write_text('{"rows": []}')
    monkeypatch.setattr(sys, "argv", ["pick_replay.py", "--from-rows", str(bad)])
    with pytest.raises(SystemExit, match="not a pick_replay --out file"):
        mod.main()
    monkeypatch.setattr(sys, "argv", ["pick_replay.py", tiny_ckpt, "--patch", "-1"])
    with pytest.raises(SystemExit, match="--patch"):
        mod.main()
