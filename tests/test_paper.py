"""`ffan paper`: the paper's experiments run end to end on tiny checkpoints and goal sets."""

import io
import json
import os
import shutil
import zipfile

import numpy as np
import pytest

from ffan_jax.config import load_config
from ffan_jax.paper import file_fingerprint, fingerprint, run_experiment


@pytest.fixture()
def paper_cfg(tiny_ckpt, tiny_ffn_ckpt, tiny_goals, tmp_path_factory):
    cfg = load_config("paper")
    # The FFN variant trained on procedural folds too ("ffn-procedural") gets a copy of the
    # tiny FFN checkpoint, a directory of its own.
    proc = str(tmp_path_factory.mktemp("ffn_procedural") / "ckpt")
    shutil.copytree(tiny_ffn_ckpt, proc)
    cfg.update(
        ckpt=tiny_ckpt, ffn_ckpt=tiny_ffn_ckpt, ffn_procedural_ckpt=proc, goals_dir=tiny_goals
    )
    # The tiny goal dirs hold aligned, hard and multistep.
    cfg["experiments"]["fig5"]["runs"] = [
        (s, m, None) for s in ("aligned", "hard") for m in ("ffn", "ffan", "ffan-gt")
    ]
    cfg["experiments"]["table2"]["runs"] = [("hard", "ffan", k) for k in (1, 2)]
    cfg["experiments"]["qualitative"]["runs"] = [("hard", "ffn", None), ("hard", "ffan", None)]
    cfg["experiments"]["fig6"]["iterations"] = [1, 2]
    return cfg


def test_paper_experiments_write_tables_and_plots(paper_cfg, tmp_path):
    out = str(tmp_path / "paper")
    for name in ("table1", "fig5", "table2", "fig6", "multistep", "qualitative"):
        res = run_experiment(name, paper_cfg, out, workers=1, limit=1, progress=False)
        assert os.path.exists(res["table"])
        assert "|" in res["text"]
        if res["figure"] is not None:
            assert os.path.getsize(res["figure"]) > 1000
    text = open(os.path.join(out, "table1.md")).read()
    assert "FFN" in text and "FFAN w/o alignment" in text and "4.26" in text
    # Both FFN variants, each evaluated as the FFN baseline with its own checkpoint.
    assert "| FFN + procedural folds |" in text
    proc = json.load(open(os.path.join(out, "runs", "aligned-ffn-procedural", "summary.json")))
    assert proc["method"] == "ffn"
    assert proc["paper_run"]["ckpt"] == paper_cfg["ffn_procedural_ckpt"]
    assert "FFN + procedural folds" in open(os.path.join(out, "multistep.md")).read()
    assert "K=1" in open(os.path.join(out, "table2.md")).read()
    # Shared evaluations are cached: fig5's aligned FFN run is table1's.
    s = json.load(open(os.path.join(out, "runs", "aligned-ffn", "summary.json")))
    ffn = paper_cfg["ffn_ckpt"]
    goals = file_fingerprint(os.path.join(paper_cfg["goals_dir"], "aligned.npz"))
    want = {"ckpt": ffn, "fingerprint": fingerprint(ffn), "goals": goals, "limit": 1, "k": None}
    assert s["paper_run"] == want
    summary = os.path.join(out, "runs", "aligned-ffn", "summary.json")
    mtime = os.path.getmtime(summary)
    run_experiment("table1", paper_cfg, out, workers=1, limit=1, progress=False)
    assert os.path.getmtime(summary) == mtime
    # A checkpoint changed at the same path (rebundled) is evaluated again, never reused.
    copy = str(tmp_path / "ffn_copy")
    shutil.copytree(ffn, copy)
    paper_cfg["ffn_ckpt"] = copy
    run_experiment("table1", paper_cfg, out, workers=1, limit=1, progress=False)
    mtime = os.path.getmtime(summary)
    with open(os.path.join(copy, "README.md"), "w") as f:
        f.write("notes\n")  # documentation does not change what is evaluated
    assert fingerprint(copy) == fingerprint(ffn)
    with open(os.path.join(copy, "policy.json"), "w") as f:
        json.dump({}, f)  # any other file changes the fingerprint
    assert fingerprint(copy) != fingerprint(ffn)
    run_experiment("table1", paper_cfg, out, workers=1, limit=1, progress=False)
    assert os.path.getmtime(summary) > mtime
    # So is a goal set rebuilt at the same path.
    goal_copy = str(tmp_path / "goals_copy")
    shutil.copytree(paper_cfg["goals_dir"], goal_copy)
    paper_cfg["goals_dir"] = goal_copy
    mtime = os.path.getmtime(summary)
    run_experiment("table1", paper_cfg, out, workers=1, limit=1, progress=False)
    assert os.path.getmtime(summary) == mtime  # the same contents elsewhere: reused
    path = os.path.join(goal_copy, "aligned.npz")
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    buf = io.BytesIO()
    np.save(buf, np.load(io.BytesIO(members["goals.npy"])) + np.float32(1e-4))
    members["goals.npy"] = buf.getvalue()  # a goal set rebuilt differently
    with zipfile.ZipFile(path, "w") as z:
        for n, data in members.items():
            z.writestr(n, data)
    assert file_fingerprint(path) != goals
    run_experiment("table1", paper_cfg, out, workers=1, limit=1, progress=False)
    assert os.path.getmtime(summary) > mtime


def test_paper_errors(paper_cfg, tmp_path):
    with pytest.raises(ValueError, match="unknown experiment"):
        run_experiment("table9", paper_cfg, str(tmp_path))
    saved = paper_cfg["ffn_procedural_ckpt"]
    paper_cfg["ffn_procedural_ckpt"] = str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="ffn_procedural_ckpt"):
        run_experiment("table1", paper_cfg, str(tmp_path))
    del paper_cfg["ffn_procedural_ckpt"]
    with pytest.raises(ValueError, match="ffn_procedural_ckpt"):
        run_experiment("multistep", paper_cfg, str(tmp_path))
    paper_cfg["ffn_procedural_ckpt"] = saved
    paper_cfg["ffn_ckpt"] = str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="not found"):
        run_experiment("table1", paper_cfg, str(tmp_path))


def test_a_k_equal_to_the_checkpoints_own_shares_its_run(paper_cfg, tmp_path):
    ckpt = str(tmp_path / "ckpt")
    shutil.copytree(paper_cfg["ckpt"], ckpt)
    with open(os.path.join(ckpt, "policy.json"), "w") as f:
        json.dump({"iterations": 1}, f)
    paper_cfg["ckpt"] = ckpt
    paper_cfg["experiments"]["table2"]["runs"] = [("hard", "ffan", 1)]
    out = str(tmp_path / "paper")
    run_experiment("table2", paper_cfg, out, workers=1, limit=1, progress=False)
    assert sorted(os.listdir(os.path.join(out, "runs"))) == ["hard-ffan"]


def test_fig6_draws_the_bundles_flow_average_beside_the_single_pass(paper_cfg, tmp_path):
    """A bundle whose policy.json averages the flow over the mesh's symmetries gets both curves
    (and table rows) in Fig. 6."""
    ck = str(tmp_path / "ckpt")
    shutil.copytree(paper_cfg["ckpt"], ck)
    with open(os.path.join(ck, "policy.json"), "w") as f:
        json.dump({"iterations": 1, "flow_average": "mesh"}, f)
    cfg = dict(paper_cfg, ckpt=ck)
    res = run_experiment("fig6", cfg, str(tmp_path / "paper"), workers=1, progress=False)
    lines = [ln for ln in res["text"].splitlines() if ln.startswith("| aligned")]
    assert len(lines) == 4  # (none, mesh) x K = 1, 2
    by = {(ln.split("|")[2].strip(), ln.split("|")[3].strip()): ln.split("|")[4] for ln in lines}
    assert set(by) == {("none", "1"), ("none", "2"), ("mesh", "1"), ("mesh", "2")}
    assert by["none", "1"] != by["mesh", "1"]  # four maps of an untrained FlowNet differ
    assert os.path.getsize(res["figure"]) > 1000
