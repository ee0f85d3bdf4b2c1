"""`ffan paper NAME`: the paper's experiments, defined in experiments/paper.py.

Each experiment writes OUT/NAME.md (its table, as printed) and OUT/NAME.png (its plot) from
closed-loop evaluations with the bundled checkpoints. An evaluation is cached under
OUT/runs/SET-METHOD[-kK]/ (the per-goal CSV, summary and final cloth of `ffan eval`) and reused
when its summary names the same checkpoint (its path and the `fingerprint` of its files), goal
limit and K; `fresh=True` reruns it.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

import ffan_jax.baselines.ffn  # noqa: F401  (registers the FFN baseline's method)
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.eval.closed_loop import evaluate
from ffan_jax.eval.report import draw_cloth, write_results

__all__ = ["EXPERIMENTS", "run_experiment"]

EXPERIMENTS = ("table1", "fig5", "table2", "fig6", "multistep", "qualitative")
LABELS = {
    "ffn": "FFN",
    "ffn-procedural": "FFN + procedural folds",
    "ffan": "FFAN",
    "ffan-gt": "FFAN-GT",
    "ffan-noalign": "FFAN w/o alignment",
}


class _Runs:
    """Closed-loop evaluations, cached on disk."""

    def __init__(self, cfg: dict, out: str, *, workers, limit, fresh: bool, progress: bool):
        self.cfg, self.out = cfg, out
        self.workers, self.limit, self.fresh, self.progress = workers, limit, fresh, progress

    def ckpt(self, method: str) -> str:
        return self.cfg[CKPT_KEYS.get(method, "ckpt")]

    def get(self, set_name: str, method: str, k: int | None) -> dict:
        """(summary, per-goal rows, achieved (G, N, 3)) of one evaluation. A K equal to the
        checkpoint's own (its policy.json's) is the same policy as no K: one run serves both."""
        if k is not None and _evaluated_as(method) != "ffn" and k == _bundled_k(self.ckpt(method)):
            k = None
        tag = f"{set_name}-{method}" + ("" if k is None else f"-k{k}")
        d = os.path.join(self.out, "runs", tag)
        spath = os.path.join(d, "summary.json")
        ckpt = self.ckpt(method)
        goals = os.path.join(self.cfg["goals_dir"], f"{set_name}.npz")
        want = {
            "ckpt": ckpt,
            "fingerprint": fingerprint(ckpt),
            "goals": file_fingerprint(goals) if os.path.exists(goals) else None,
            "limit": self.limit,
            "k": k,
        }
        if not self.fresh and os.path.exists(spath):
            with open(spath) as f:
                s = json.load(f)
            if s.get("paper_run") == want and os.path.exists(os.path.join(d, "achieved.npz")):
                return _load_run(d)
        overrides = {} if k is None else {"iterations": k}
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(desc=f"paper: {tag}", unit="action", file=sys.stderr)
        res = evaluate(
            set_name,
            self.ckpt(method),
            _evaluated_as(method),
            goals_dir=self.cfg["goals_dir"],
            workers=self.workers,
            limit=self.limit,
            progress=None if bar is None else bar.update,
            policy_overrides=overrides,
        )
        if bar is not None:
            bar.close()
        res.summary["paper_run"] = want
        write_results(res, d)
        return _load_run(d)


# The config key of each method's checkpoint; the FFAN methods use "ckpt".
CKPT_KEYS = {"ffn": "ffn_ckpt", "ffn-procedural": "ffn_procedural_ckpt"}


def _evaluated_as(method: str) -> str:
    """The `ffan eval` method a paper method runs: "ffn-procedural" is the FFN baseline with
    the checkpoint trained on FFAN's procedural folds too (experiments/ffn_procedural.py)."""
    return "ffn" if method == "ffn-procedural" else method


def _bundled_policy(cfg) -> dict:
    """The FFAN checkpoint's policy.json ({} when it has none)."""
    path = os.path.join(cfg["ckpt"], "policy.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def _bundled_k(ckpt_dir: str) -> int:
    """The K an FFAN checkpoint's policy runs with: its policy.json's, else PolicyConfig's."""
    from ffan_jax.policy import PolicyConfig

    path = os.path.join(ckpt_dir, "policy.json")
    if os.path.exists(path):
        with open(path) as f:
            return int(json.load(f).get("iterations", PolicyConfig().iterations))
    return PolicyConfig().iterations


def fingerprint(ckpt_dir: str) -> str:
    """12 hex digits of the SHA-256 of every file under a checkpoint directory (paths and
    contents) but its Markdown notes (*.md, which document it and change no evaluation): a
    cached evaluation is reused only for the very checkpoint it ran, not for a rebundled one at
    the same path."""
    import hashlib

    h = hashlib.sha256()
    for root, dirs, files in os.walk(ckpt_dir):
        dirs.sort()
        for name in sorted(files):
            if name.endswith(".md"):
                continue
            path = os.path.join(root, name)
            h.update(os.path.relpath(path, ckpt_dir).encode() + b"\0")
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()[:12]


def file_fingerprint(path: str) -> str:
    """12 hex digits of the SHA-256 of one file's contents: a cached evaluation is reused only
    on the very goal set it ran, not on one rebuilt at the same path."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:12]


def _load_run(d: str) -> dict:
    import csv

    with open(os.path.join(d, "summary.json")) as f:
        summary = json.load(f)
    with open(os.path.join(d, "goals.csv")) as f:
        rows = list(csv.DictReader(f))
    achieved = np.load(os.path.join(d, "achieved.npz"))["achieved"]
    return {"summary": summary, "rows": rows, "achieved": achieved}


def _ms(stats: dict) -> str:
    return f"{stats['mean']:.2f} +- {stats['std']:.2f}"


def _table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ---------------------------------------------------------------------------- experiments
def _table1(spec, runs: _Runs, cfg) -> tuple[str, object]:
    rows = []
    for s, m, k in spec["runs"]:
        r = runs.get(s, m, k)["summary"]
        rows.append([LABELS[m], _ms(r["particle_mm"]), f"{r['particle_mm']['median']:.2f}",
                     _ms(r["aligned_mm"]), str(r["goals"])])  # fmt: skip
    r0 = runs.get(*spec["runs"][0])["summary"]
    rows.append(["(no action)", _ms(r0["no_action_particle_mm"]),
                 f"{r0['no_action_particle_mm']['median']:.2f}",
                 _ms(r0["no_action_aligned_mm"]), str(r0["goals"])])  # fmt: skip
    p = cfg["paper"]
    rows.append(
        ["paper: FFN / FFAN", f"{p['ffn_aligned_mm']} / {p['ffan_aligned_mm']}", "", "", "40"]
    )
    text = "Table I: aligned goals, mean particle distance (mm)\n\n" + _table(
        ["method", "particle mm (mean +- std)", "median", "aligned mm", "goals"], rows
    )
    return text, None


def _grouped_bars(data, sets, methods, title, path):
    """data[(set, method)] = summary; two panels, one per metric, error bars = std."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    w = 0.8 / len(methods)
    x = np.arange(len(sets))
    for ax, metric, name in zip(
        axes,
        ("particle_mm", "aligned_mm"),
        ("particle distance (mm)", "alignment-invariant distance (mm)"),
        strict=True,
    ):
        for i, m in enumerate(methods):
            mean = [data[(s, m)][metric]["mean"] for s in sets]
            std = [data[(s, m)][metric]["std"] for s in sets]
            ax.bar(x + (i - (len(methods) - 1) / 2) * w, mean, w, yerr=std, capsize=3,
                   label=LABELS[m])  # fmt: skip
        ax.set_xticks(x, sets)
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fig5(spec, runs: _Runs, cfg, png: str):
    data = {(s, m): runs.get(s, m, k)["summary"] for s, m, k in spec["runs"]}
    sets = list(dict.fromkeys(s for s, _, _ in spec["runs"]))
    methods = list(dict.fromkeys(m for _, m, _ in spec["runs"]))
    rows = [
        [s, LABELS[m], _ms(data[(s, m)]["particle_mm"]), _ms(data[(s, m)]["aligned_mm"]),
         str(data[(s, m)]["failed_actions"])]
        for s in sets for m in methods
    ]  # fmt: skip
    rows += [[s, "(no action)", _ms(data[(s, methods[0])]["no_action_particle_mm"]),
              _ms(data[(s, methods[0])]["no_action_aligned_mm"]), ""] for s in sets]  # fmt: skip
    _grouped_bars(data, sets, methods, "Fig. 5: single-step goals by rotation (mean +- std)", png)
    text = "Fig. 5: single-step goal sets (mm, mean +- std)\n\n" + _table(
        ["set", "method", "particle mm", "aligned mm", "failed actions"], rows
    )
    return text, png


def _table2(spec, runs: _Runs, cfg):
    sets = list(dict.fromkeys(s for s, _, _ in spec["runs"]))
    ks = list(dict.fromkeys(k for _, _, k in spec["runs"]))
    rows = []
    for s in sets:
        r = [s]
        for k in ks:
            sm = runs.get(s, "ffan", k)["summary"]
            r += [_ms(sm["particle_mm"]), _ms(sm["aligned_mm"])]
        rows.append(r)
    head = ["set"] + [f"K={k} {metric}" for k in ks for metric in ("particle mm", "aligned mm")]
    text = (
        "Table II: FFAN without (K=1) and with (K=3) iterative correspondence (mm)\n\n"
        + _table(head, rows)
        + f"\n\npaper: FFAN without iteration {cfg['paper']['ffan_no_iteration_mm']} mm, with "
        f"{cfg['paper']['ffan_aligned_mm']} mm (aligned set)"
    )
    return text, None


def _fig6(spec, runs: _Runs, cfg, png: str):
    from ffan_jax.train.flow_eval import validation_flow_error

    ck = os.path.join(cfg["ckpt"], "flownet")
    avg = _bundled_policy(cfg).get("flow_average", "none")  # the bundle's, dashed beside
    averages = ("none",) if avg == "none" else ("none", avg)
    rows = validation_flow_error(ck, spec["iterations"], averages=averages)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for rot, name in ((False, "aligned goals"), (True, "rotated goals (+-180 deg)")):
        for a in averages:
            pts = [
                r
                for r in rows
                if r["val_goals_rotated"] == rot and r.get("flow_average", "none") == a
            ]
            label = name if a == "none" else f"{name}, flow averaged ({a})"
            ax.plot(
                [r["iterations"] for r in pts],
                [r["flow_error_mm"] for r in pts],
                "o-" if a == "none" else "s--",
                label=label,
                color=None if a == "none" else ax.lines[-1].get_color(),
            )
        ax.axhline(pts[0]["zero_flow_baseline_mm"], ls=":", lw=1, color=ax.lines[-1].get_color())
    ax.set_xlabel("iterations K (Alg. 1)")
    ax.set_ylabel("validation flow error (mm)")
    ax.set_xticks(spec["iterations"])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, title="dotted: zero flow", title_fontsize=7)
    ax.set_title(f"Fig. 6: flow error against K ({rows[0]['samples']} val samples)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    table = _table(
        ["goals", "flow average", "K", "flow error mm", "zero-flow mm", "samples"],
        [["rotated" if r["val_goals_rotated"] else "aligned", r.get("flow_average", "none"),
          str(r["iterations"]), f"{r['flow_error_mm']:.2f}", f"{r['zero_flow_baseline_mm']:.2f}",
          str(r["samples"])]
         for r in rows],
    )  # fmt: skip
    return "Fig. 6: validation flow error (unweighted, mm) against K\n\n" + table, png


def _multistep(spec, runs: _Runs, cfg):
    rows = []
    for s, m, k in spec["runs"]:
        r = runs.get(s, m, k)["summary"]
        rows.append([LABELS[m], _ms(r["particle_mm"]), _ms(r["aligned_mm"]), str(r["goals"])])
    r0 = runs.get(*spec["runs"][0])["summary"]
    rows.append(["(no action)", _ms(r0["no_action_particle_mm"]),
                 _ms(r0["no_action_aligned_mm"]), str(r0["goals"])])  # fmt: skip
    text = "Multi-step goals (mm, one action per sub-goal)\n\n" + _table(
        ["method", "particle mm", "aligned mm", "goals"], rows
    )
    return text, None


def _qualitative(spec, runs: _Runs, cfg, png: str):
    from ffan_jax.data.goals import load_goal_set

    (s, m_a, k_a), (_, m_b, k_b) = spec["runs"]
    a, b = runs.get(s, m_a, k_a), runs.get(s, m_b, k_b)
    gs = load_goal_set(os.path.join(cfg["goals_dir"], f"{s}.npz"))
    g_count = len(a["rows"])
    pick = np.linspace(0, g_count - 1, min(spec["goals"], g_count)).round().astype(int)
    plt = _plt()
    cols = [("start", None), ("goal", None), (LABELS[m_a], a), (LABELS[m_b], b)]
    fig, axes = plt.subplots(len(pick), 4, figsize=(9, 2.3 * len(pick)), squeeze=False)
    for r, g in enumerate(pick):
        clouds = [gs.start[g], gs.final_goals[g], a["achieved"][g], b["achieved"][g]]
        for c, ((name, run), pts) in enumerate(zip(cols, clouds, strict=True)):
            ax = axes[r, c]
            draw_cloth(ax, pts, 0.3, 2)
            title = name
            if run is not None:
                title += f": {float(run['rows'][g]['aligned_mm']):.1f} mm"
            elif c == 1:
                title += f" ({gs.rotation_deg[g]:+.0f} deg)"
            ax.set_title(title, fontsize=8)
        axes[r, 0].set_ylabel(str(gs.names[g])[:24], fontsize=7)
    fig.suptitle(f"{s} goals: FFN and FFAN (colour: height 0-2 cm; mm: aligned metric)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=80)
    plt.close(fig)
    rows = [[str(gs.names[g]), f"{gs.rotation_deg[g]:+.0f}", a["rows"][g]["aligned_mm"][:6],
             b["rows"][g]["aligned_mm"][:6]] for g in pick]  # fmt: skip
    text = f"Qualitative: {s} goals (aligned mm)\n\n" + _table(
        ["goal", "rotation deg", LABELS[m_a], LABELS[m_b]], rows
    )
    return text, png


_FUNCS = {
    "table1": lambda spec, runs, cfg, png: _table1(spec, runs, cfg),
    "fig5": _fig5,
    "table2": lambda spec, runs, cfg, png: _table2(spec, runs, cfg),
    "fig6": _fig6,
    "multistep": lambda spec, runs, cfg, png: _multistep(spec, runs, cfg),
    "qualitative": _qualitative,
}


def run_experiment(
    name: str,
    cfg: dict,
    out: str = "results/paper",
    *,
    workers: int | None = None,
    limit: int | None = None,
    fresh: bool = False,
    progress: bool = True,
) -> dict:
    """Run one experiment of `cfg` (experiments/paper.py); returns {"text", "table", "figure"}."""
    if name not in EXPERIMENTS:
        raise InputError(f"unknown experiment {name!r}; choose from {list(EXPERIMENTS)} or all")
    spec = cfg["experiments"][name]
    keys = {"ckpt", "ffn_ckpt"} | {
        CKPT_KEYS[m] for _, m, _ in spec.get("runs", ()) if m in CKPT_KEYS
    }
    for key in sorted(keys):
        if key not in cfg:
            raise InputError(f"the paper config has no {key!r}, which {name} needs")
        if not os.path.isdir(cfg[key]):
            raise MissingFileError(f"checkpoint directory {cfg[key]} ({key}) not found")
    os.makedirs(out, exist_ok=True)
    runs = _Runs(cfg, out, workers=workers, limit=limit, fresh=fresh, progress=progress)
    png = os.path.join(out, f"{name}.png")
    text, fig = _FUNCS[name](spec, runs, cfg, png)
    md = os.path.join(out, f"{name}.md")
    with open(md, "w") as f:
        f.write(text + "\n")
    return {"text": text, "table": md, "figure": fig}
