"""Does a validation goal tell its pick? Each sample's action replayed in the simulator from
its observation, beside the same kind of action from other picks.

PickNet's accuracy counts its first pick within 2 cm of the recorded (random) action's pick.
This tool asks how much of that pick the goal determines. For each sample of a dataset split
the cloth is reset to the observation (at rest), and pick-and-places are run that differ only
in their picks. Every place is where the picked vertex is in the goal (place = pick +
ground-truth flow, the policy's own rule), so a pick that explains the goal as well as the
recorded one lands the cloth as close to it. The picks tried, each a set of grasped vertices
(arm 2 of a two-arm action kept as recorded, unless the tried vertex replaces it):
- "label": the recorded pick vertices;
- "corner:K[:i,j]": each grid corner K, and with `--patch P` each vertex up to P grid rows
  and columns in from it (the generator jitters a corner grasp by up to 2 cells), in place of
  the recorded arm nearest to it;
- "picknet": PickNet's first pick (one pass on the predicted flow, as the trainer scores it);
- "policy": the bundle's policy without alignment (`ffan-noalign`, its policy.json's picks).
The recorded action itself (its own places) is replayed too ("recorded"): the floor that a
reset from positions at rest leaves.

A tried pick "explains the goal" when its replay's mean vertex distance to the goal is at most
the label's replay's plus `--tolerance` (mm). Printed, for all samples and per episode step:
- goal_tells_pick: no corner pick 2 cm or more from every recorded pick explains the goal;
- goal_tells_corner: no pick at another corner explains it (a corner whose inner vertex, one
  cell in along both axes, is 2 cm or more from every recorded pick);
- replay_oracle_within2cm: the tried label-free pick whose replay lands closest, within 2 cm
  of a recorded pick; replay_corner_inner_within2cm: the inner vertex of the corner of the
  closest corner pick, within 2 cm (a search with the simulator in the loop);
- PickNet's and the policy's picks: within 2 cm of a recorded pick, and explaining the goal;
- the median replay distances (recorded, label).

Usage: python experiments/tools/pick_replay.py CKPT [--split val] [--patch 2] [--limit N]
       [--workers 2] [--tolerance 1.0] [--out results/pick_replay.json] [DATA_DIR]
       python experiments/tools/pick_replay.py --from-rows FILE [--tolerance T] [DATA_DIR]
(CKPT: a bundle from `ffan bundle`; DATA_DIR defaults to the default config's cached dataset.
--out keeps every replay's distance, which --from-rows summarises again without the
simulator, at another tolerance. With --out each replay is also appended to OUT.partial.jsonl
as it ends, so a stopped run, rerun with the same arguments, replays only what is left.)
"""

import argparse
import functools
import json
import os

import numpy as np

from ffan_jax.geometry import corner_ij, inner_corner_ids
from ffan_jax.sim.pool import SimPool, worker_sim


def corner_candidates(grid: int, patch: int = 0) -> dict[str, int]:
    """{name: vertex}: each grid corner's (patch + 1)^2 vertices that lie within `patch` grid
    cells of it per axis, inwards ("corner:K" for the corner itself, "corner:K:i,j" for the
    vertex i grid rows and j grid columns in from it)."""
    out = {}
    for k, (r0, c0) in enumerate(corner_ij(grid).tolist()):
        for i in range(patch + 1):
            for j in range(patch + 1):
                r = r0 + (i if r0 == 0 else -i)
                c = c0 + (j if c0 == 0 else -j)
                out[f"corner:{k}" + (f":{i},{j}" if i or j else "")] = r * grid + c
    return out


def _replay(cloth, job):
    """job: (sample, name, obs (N, 3), pick (2, 3), place (2, 3)) -> (sample, name, the final
    (N, 3) positions, whether a grasp slipped); a diverged or refused action gives (sample,
    name, None, the error's text)."""
    from ffan_jax.sim.cloth import SimulationDiverged

    i, name, obs, pick, place = job
    sim = worker_sim(cloth)  # this process's simulator, the dataset's (`ffan_jax.sim.pool`)
    sim.reset(obs)
    try:
        res = sim.pick_and_place(pick, place)
    except (SimulationDiverged, ValueError) as e:
        return i, name, None, str(e)
    return i, name, sim.positions(), bool(res.slipped.any())


def _hypotheses(obs, goal, pv, pick, place, cands):
    """{name: (pick (2, 3), place (2, 3))}: the recorded action, the label's vertices with
    flow places, and each of `cands` ({name: vertex}) in place of the nearest recorded arm."""
    active = pv >= 0
    nan = np.full(3, np.nan)

    def action(verts):
        p = np.stack([obs[v] if v >= 0 else nan for v in verts])
        q = np.stack([goal[v] if v >= 0 else nan for v in verts])
        return p, q

    out = {
        "recorded": (
            np.where(active[:, None], pick, np.nan),
            np.where(active[:, None], place, np.nan),
        ),
        "label": action(pv),
    }
    for name, v in cands.items():
        arms = np.flatnonzero(active)
        k = arms[np.argmin(np.linalg.norm(obs[pv[arms]] - obs[v], axis=-1))]
        verts = pv.copy()
        verts[k] = v
        if active.all() and verts[0] == verts[1]:  # the kept arm already grasps v
            verts[1 - k] = -1
        out[name] = action(verts)
    return out


def summarize(rows, obs, pv, grid, split, patch, tol) -> None:
    """Print the rows' shares (all, then per episode step) at `tol` mm; obs and pv are the
    split's, for the corners' inner vertices."""
    inner = inner_corner_ids(grid).tolist()
    out_rows = []
    for r in rows:
        i, d = r["sample"], r["mm"]
        true = obs[i][pv[i][pv[i] >= 0]]
        ok = {k: v <= d["label"] + tol for k, v in d.items()}
        told = not any(ok.get(k) and r["far"][k] for k in r["far"] if k.startswith("corner"))
        tried = {k: v for k, v in d.items() if k in r["far"]}  # the label-free candidates
        best = min(tried, key=tried.get)
        corner = {k: v for k, v in tried.items() if k.startswith("corner")}
        k = int(min(corner, key=corner.get).split(":")[1])  # the best corner pick's corner
        near = [bool(np.linalg.norm(true - obs[i][v], axis=-1).min() < 0.02) for v in inner]
        # The goal tells the corner: no pick at a corner whose inner vertex is 2 cm or more
        # from every recorded pick explains it.
        told_corner = not any(
            ok.get(c) and not near[int(c.split(":")[1])] for c in r["far"] if c.startswith("corner")
        )
        out_rows.append(
            {**r, "explains": ok, "told": told, "told_corner": told_corner, "best": best}
            | {"inner": near[k]}
        )

    def share(sel):
        return float(np.mean(sel)) if len(sel) else float("nan")

    steps = sorted({r["step"] for r in out_rows})
    for name, sel in [("all", out_rows)] + [
        (s, [r for r in out_rows if r["step"] == s]) for s in steps
    ]:
        out = {"split": split, "samples": len(sel)}
        if name != "all":
            out["step"] = name
        out.update(
            goal_tells_pick=share([r["told"] for r in sel]),
            goal_tells_corner=share([r["told_corner"] for r in sel]),
            recorded_mm=float(np.median([r["mm"]["recorded"] for r in sel])),
            label_mm=float(np.median([r["mm"]["label"] for r in sel])),
            replay_oracle_within2cm=share([not r["far"][r["best"]] for r in sel]),
            replay_corner_inner_within2cm=share([r["inner"] for r in sel]),
        )
        for k in ("picknet", "policy"):
            out[f"{k}_within2cm"] = share([not r["far"][k] for r in sel])
            out[f"{k}_explains_goal"] = share([r["explains"].get(k, False) for r in sel])
            out[f"{k}_within2cm_or_explains"] = share(
                [(not r["far"][k]) or r["explains"].get(k, False) for r in sel]
            )
        out.update(tolerance_mm=tol, patch=patch)
        print(json.dumps(out))


def _resume(path: str, header: dict, dist: list, note: list):
    """Open `path` for appending finished replays. A file there from a run with the same
    header has its replays read into dist / note (a torn last line, from a kill, is dropped);
    one from another run is refused, naming what differs."""
    if os.path.exists(path):
        with open(path) as f:
            lines = f.read().split("\n")
        try:
            have = json.loads(lines[0])
        except json.JSONDecodeError:
            raise SystemExit(
                f"error: {path} is not a pick_replay partial file; remove it"
            ) from None
        if have != header:
            diff = sorted(k for k in header.keys() | have.keys() if have.get(k) != header.get(k))
            raise SystemExit(
                f"error: {path} is from another run (differs in {', '.join(diff)}); "
                "remove it or give another --out"
            )
        for line in lines[1:]:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # the line a kill cut short (or the trailing empty one)
            if r["mm"] is not None:
                dist[r["i"]][r["name"]] = r["mm"]
            if r["note"] is not None:
                note[r["i"]][r["name"]] = r["note"]
        f = open(path, "a")
        if lines[-1] != "":
            f.write("\n")  # end the torn line, so the next record starts a line of its own
        return f
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    f = open(path, "w")
    f.write(json.dumps(header) + "\n")
    return f


def _read_rows(path: str) -> dict:
    """A saved --out file, checked: {"split", "patch", "data_dir", "rows"}."""
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: cannot read {path} as a pick_replay --out file: {e}") from None
    missing = [
        k
        for k in ("split", "patch", "data_dir", "rows")
        if not isinstance(saved, dict) or k not in saved
    ]
    if missing:
        raise SystemExit(f"error: {path} is not a pick_replay --out file (no {', '.join(missing)})")
    return saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt", nargs="?", default=None)
    ap.add_argument("data_dir", nargs="?", default=None)
    ap.add_argument(
        "--from-rows", default=None, metavar="FILE", help="summarise a run's --out, no replays"
    )
    ap.add_argument("--split", default="val")
    ap.add_argument("--limit", type=int, default=0, help="only the first N samples")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--patch", type=int, default=0, help="also the vertices within this many cells of a corner"
    )
    ap.add_argument("--tolerance", type=float, default=1.0, help="mm above the label's replay")
    ap.add_argument("--out", default=None, help="also write the per-sample rows here (JSON)")
    args = ap.parse_args()
    if args.limit < 0 or args.workers < 1 or args.patch < 0 or not args.tolerance >= 0:
        raise SystemExit("error: --limit, --patch and --tolerance >= 0 and --workers >= 1 please")
    if args.from_rows is None:
        if args.ckpt is None:
            raise SystemExit("error: give CKPT (a bundle from `ffan bundle`) or --from-rows FILE")
        for stage in ("flownet", "picknet"):
            if not os.path.isdir(os.path.join(args.ckpt, stage)):
                raise SystemExit(
                    f"error: {args.ckpt} has no {stage}/ (a bundle from `ffan bundle`)"
                )

    import jax
    import jax.numpy as jnp

    from ffan_jax.checkpoints import load_policy, load_trained
    from ffan_jax.config import load_config
    from ffan_jax.data import cache as data_cache
    from ffan_jax.data.generate import DataConfig
    from ffan_jax.data.loader import batch_graph, load_split
    from ffan_jax.models.picknet import picknet1_features
    from ffan_jax.sim.folds import flat_cloth_edges

    data_dir = args.data_dir or data_cache.resolve_data_dir(load_config("default"))["data"]["dir"]
    if args.from_rows is not None:
        saved = _read_rows(args.from_rows)
        # --from-rows FILE [DATA_DIR]: the one positional is the dataset (default: the run's)
        ds = load_split(args.ckpt or saved["data_dir"], saved["split"])
        obs, pv = np.asarray(ds.arrays["obs"]), np.asarray(ds.arrays["pick_vertex"])
        summarize(saved["rows"], obs, pv, ds.grid, saved["split"], saved["patch"], args.tolerance)
        return
    ds = load_split(data_dir, args.split)
    keys = ("obs", "goal", "pick_vertex", "pick", "place", "step")
    obs, goal, pv, pick, place, steps = (np.asarray(ds.arrays[k]) for k in keys)
    n = len(obs) if not args.limit else min(args.limit, len(obs))
    grid = ds.grid
    corners = corner_candidates(grid, args.patch)
    with open(os.path.join(data_dir, "config.json")) as f:
        cloth = DataConfig.from_json(json.load(f)).cloth_config()

    flownet, _ = load_trained(os.path.join(args.ckpt, "flownet"), "flownet")
    picknets, _ = load_trained(os.path.join(args.ckpt, "picknet"), "picknet")
    graph = batch_graph(obs[:1].astype(np.float32), flat_cloth_edges(grid))
    policy, params, _ = load_policy(args.ckpt, "ffan-noalign")

    @jax.jit
    def picks(o, g, key):
        f = flownet(graph, o[None], g[None])[0]
        logits = picknets["picknet1"].logits(graph, picknet1_features(o[None], f[None]))[0]
        return jnp.argmax(logits), policy(params, o, g, graph, key).pick_vertex[0]

    jobs, meta = [], []
    for i in range(n):
        o, g = obs[i].astype(np.float32), goal[i].astype(np.float32)
        v_net, v_pol = (int(x) for x in picks(o, g, jax.random.PRNGKey(i)))
        cands = {**corners, "picknet": v_net, "policy": v_pol}
        hyps = _hypotheses(
            obs[i].astype(np.float64),
            goal[i].astype(np.float64),
            pv[i].copy(),
            pick[i].astype(np.float64),
            place[i].astype(np.float64),
            cands,
        )
        true = obs[i][pv[i][pv[i] >= 0]]
        far = {
            name: bool(np.linalg.norm(true - obs[i][v], axis=-1).min() >= 0.02)
            for name, v in cands.items()
        }
        meta.append({"sample": i, "step": int(steps[i]), "far": far})
        jobs += [(i, name, obs[i].astype(np.float64), p, q) for name, (p, q) in hyps.items()]

    dist = [dict() for _ in range(n)]
    note = [dict() for _ in range(n)]
    # With --out, every finished replay is appended to OUT.partial.jsonl at once, so a stopped
    # run resumes where it was: a rerun with the same arguments replays only the rest.
    partial = None
    if args.out:
        header = {"split": args.split, "patch": args.patch, "samples": n, "data_dir": data_dir}
        header["ckpt"] = os.path.abspath(args.ckpt)
        partial = _resume(f"{args.out}.partial.jsonl", header, dist, note)
        jobs = [j for j in jobs if j[1] not in dist[j[0]] and j[1] not in note[j[0]]]
    from tqdm import tqdm

    with SimPool(args.workers, cloth) as pool:  # spawned: JAX is loaded here
        it = pool.imap_unordered(functools.partial(_replay, cloth), jobs)
        for i, name, pos, extra in tqdm(it, total=len(jobs), desc="replays", unit="action"):
            mm = None if pos is None else float(np.linalg.norm(pos - goal[i], axis=-1).mean() * 1e3)
            text = extra if pos is None else ("slipped" if extra else None)
            if mm is not None:
                dist[i][name] = mm
            if text is not None:
                note[i][name] = text
            if partial is not None:
                partial.write(json.dumps({"i": i, "name": name, "mm": mm, "note": text}) + "\n")
                partial.flush()
    if partial is not None:
        partial.close()

    rows = [
        {**m, "mm": d, "notes": nt}
        for m, d, nt in zip(meta, dist, note, strict=True)
        if "label" in d
    ]
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            saved = {"split": args.split, "patch": args.patch, "data_dir": data_dir, "rows": rows}
            json.dump(saved, f, indent=1)
        os.remove(f"{args.out}.partial.jsonl")
    summarize(rows, obs, pv, grid, args.split, args.patch, args.tolerance)


if __name__ == "__main__":
    main()
