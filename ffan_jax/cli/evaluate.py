"""`ffan eval`, `ffan eval-merge` and `ffan paper`: closed-loop evaluation."""

from __future__ import annotations

import sys

from ffan_jax.cli.common import FLOW_AVERAGES, SEARCH_SCORES, add_alignment_args

# `ffan eval` flags that are `PolicyConfig` fields of the same name, and the camera policy's
# `search_points`, `fit_turns`, `pick_reach` and `place_fit` (None: the checkpoint's policy.json or
# camera_policy.json, or the default); on/off flags become booleans.
POLICY_FLAGS = (
    "iterations",
    "first_pass",
    "search_angles",
    "shape_rounds",
    "shape_grid",
    "search_batch",
    "search_place",
    "shape_static",
    "search_score",
    "keep_identity",
    "identity_tolerance",
    "shape_guard",
    "turns",
    "flow_average",
    "pick_average",
    "pick_combine",
    "search_points",
    "fit_turns",
    "pick_reach",
    "place_fit",
)


def policy_overrides(args) -> dict:
    """The `PolicyConfig` overrides of `ffan eval`'s flags (RANSAC's always)."""
    from ffan_jax.align.ransac import RansacConfig

    out = {"ransac": RansacConfig(hypotheses=args.hypotheses, eps=args.eps, in_plane=True)}
    for name in POLICY_FLAGS:
        value = getattr(args, name)
        if value is not None:
            out[name] = {"on": True, "off": False}.get(value, value)
    return out


def _eval(args) -> None:
    import ffan_jax.baselines.ffn  # noqa: F401  (registers the FFN baseline's method)
    from ffan_jax.eval.report import format_table
    from ffan_jax.eval.suite import evaluate_sets

    methods = args.method
    if args.input == "camera":  # each method's camera-input form (ffan -> ffan-camera)
        methods = ",".join(f"{m}-camera" for m in args.method.split(","))
    summaries = evaluate_sets(
        args.set,
        methods,
        {"default": args.ckpt, "ffn": args.ffn_ckpt},
        args.out,
        goals_dir=args.goals_dir,
        workers=args.workers,
        limit=args.limit,
        seed=args.seed,
        policy_overrides=policy_overrides(args),
        shard_index=args.shard_index,
        num_shards=args.num_shards,
        goal_camera=_goal_camera(args),
    )
    print(format_table(summaries))


def _goal_camera(args) -> dict | None:
    """--goal-camera-height / --goal-image-size as `evaluate`'s goal_camera (camera input)."""
    cam = {
        k: v
        for k, v in (("height", args.goal_camera_height), ("image_size", args.goal_image_size))
        if v is not None
    }
    if cam and args.input != "camera":
        from ffan_jax.errors import InputError

        raise InputError("--goal-camera-height and --goal-image-size need --input camera")
    return cam or None


def _eval_merge(args) -> None:
    from ffan_jax.eval.report import format_table, merge_shard_dirs

    print(format_table(merge_shard_dirs(args.dirs, args.goals_dir)))


def _paper(args) -> None:
    from ffan_jax.config import load_config
    from ffan_jax.eval.suite import parse_names
    from ffan_jax.paper import EXPERIMENTS, run_experiment

    cfg = load_config(args.config)
    for key in ("ckpt", "ffn_ckpt", "ffn_procedural_ckpt", "goals_dir"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    for n in parse_names(args.name, EXPERIMENTS, "experiment"):
        out = run_experiment(
            n, cfg, args.out, workers=args.workers, limit=args.limit, fresh=args.fresh
        )
        print(out["text"] + "\n", flush=True)
        figure = f", {out['figure']}" if out["figure"] else ""
        print(f"wrote {out['table']}{figure}", file=sys.stderr)


def add(sub) -> None:
    e = sub.add_parser("eval", help="closed-loop evaluation of a checkpoint on goal sets")
    e.add_argument("--set", default="hard", help="aligned, easy, medium, hard, multistep, or all")
    e.add_argument(
        "--method",
        default="ffan",
        help="ffan, ffan-gt, ffan-noalign, ffan-gtflow (oracle flow; with --input camera, each "
        "observed point's exact flow), ffn (comma list), or all",
    )
    e.add_argument(
        "--input",
        choices=("mesh", "camera"),
        default="mesh",
        help="what the policy sees: the simulator's mesh, or clouds from the top camera "
        "(each method's -camera form; docs/camera.md)",
    )
    e.add_argument(
        "--goal-camera-height",
        type=float,
        default=None,
        help="--input camera: the goal seen by a top camera this high (m; default 0.65, the "
        "observation's)",
    )
    e.add_argument(
        "--goal-image-size",
        type=int,
        default=None,
        help="--input camera: the goal camera's depth image size (px; default 64)",
    )
    e.add_argument("--ckpt", default="checkpoints/ffan", help="FFAN: holds flownet/, picknet/")
    e.add_argument(
        "--ffn-ckpt", default="checkpoints/ffn", help="FFN: holds ffn_flownet/, ffn_picknet/"
    )
    e.add_argument("--out", default="results/eval", help="writes OUT/SET-METHOD/")
    e.add_argument("--goals-dir", default="datasets/goals")
    e.add_argument("--workers", type=int, default=None, help="simulator processes (all cores)")
    e.add_argument("--limit", type=int, default=None, help="only the first N goals")
    e.add_argument("--iterations", type=int, default=None, help="K of the iterative flow (3)")
    add_alignment_args(e, "FFAN: ")
    e.add_argument(
        "--search-angles", type=int, default=None, help="--first-pass search: candidates (24)"
    )
    e.add_argument(
        "--search-points",
        type=int,
        default=None,
        help="--input camera, --first-pass search: points per cloud of the first pass (the "
        "search's candidates and refinements; the identity check runs on the full clouds; "
        "default: the checkpoint's camera_policy.json, or all)",
    )
    e.add_argument(
        "--fit-turns",
        type=int,
        default=None,
        help="--input camera: also try the fit composed with this many turns of the observation "
        "about its centroid, keeping the one the FlowNet explains best (default: the "
        "checkpoint's camera_policy.json, or 1: off)",
    )
    e.add_argument(
        "--pick-reach",
        type=float,
        default=None,
        help="--input camera: move each pick on the cloud's outline out towards the cloth's edge "
        "by this times its offset from its neighbours' centroid, the place by the flow "
        "extrapolated there (0-2; default: the checkpoint's camera_policy.json, or 0: off)",
    )
    e.add_argument(
        "--place-fit",
        type=int,
        default=None,
        help="--input camera: each place where the rigid motion fitted to the flow of the "
        "pick's this many nearest observed points takes it, not pick + its own flow "
        "(default: the checkpoint's camera_policy.json, or 0: off)",
    )
    e.add_argument(
        "--shape-static",
        type=float,
        default=None,
        help="FFAN: shape rounds on the vertices whose predicted flow is under this (m); 0 = "
        "all (default: the checkpoint's, or 0)",
    )
    e.add_argument(
        "--keep-identity",
        choices=("on", "off"),
        default=None,
        help="FFAN: keep the goal as given when it explains the predicted shape at least as well "
        "as the alignment (PolicyConfig.keep_identity; default: the checkpoint's, or off)",
    )
    e.add_argument(
        "--identity-tolerance",
        type=float,
        default=None,
        metavar="M",
        help="FFAN, FFAN-GT: no alignment when the fit moves the goal by at most M (m, RMS; "
        "PolicyConfig.identity_tolerance; default: the checkpoint's, or 0 = off)",
    )
    e.add_argument(
        "--turns",
        type=int,
        default=None,
        help="FFAN: average the second pass (flow and picks) over the scene turned by this "
        "many evenly spaced angles (PolicyConfig.turns; default: the checkpoint's, or 1)",
    )
    e.add_argument(
        "--flow-average",
        choices=FLOW_AVERAGES,
        default=None,
        help="FFAN: average the second pass's flow over the cloth mesh's symmetries, 'mesh' "
        "(4 maps) or 'half-turn' (2) (PolicyConfig.flow_average; default: the checkpoint's, "
        "or none)",
    )
    e.add_argument(
        "--pick-average",
        choices=FLOW_AVERAGES,
        default=None,
        help="FFAN: average both PickNets' logits over the cloth mesh's symmetries, so that "
        "poses of a fold that they map onto each other get the mapped picks "
        "(PolicyConfig.pick_average; default: the checkpoint's, or none)",
    )
    e.add_argument(
        "--pick-combine",
        choices=("mean", "best"),  # policy.PICK_COMBINES
        default=None,
        help="FFAN: over --pick-average's maps, average the logits ('mean') or keep the picks "
        "of the map whose pick pair PickNet scores most likely ('best') "
        "(PolicyConfig.pick_combine; default: the checkpoint's, or mean)",
    )
    e.add_argument(
        "--shape-guard",
        choices=("on", "off"),
        default=None,
        help="FFAN: keep a shape round's fit only when its predicted shape lies closer to the "
        "aligned goal (PolicyConfig.shape_guard; default: the checkpoint's, or off)",
    )
    e.add_argument(
        "--search-score",
        choices=SEARCH_SCORES,
        default=None,
        help="FFAN, --first-pass search: how candidates are ranked (default: the checkpoint's, "
        "or inliers)",
    )
    e.add_argument("--seed", type=int, default=0, help="RANSAC sampling seed")
    e.add_argument("--eps", type=float, default=0.01, help="RANSAC inlier threshold (m)")
    e.add_argument("--hypotheses", type=int, default=4096, help="RANSAC hypotheses M")
    e.add_argument("--shard-index", type=int, default=0, help="this machine's part of each set")
    e.add_argument("--num-shards", type=int, default=1, help="parts each set is split into")
    e.set_defaults(func=_eval)

    em = sub.add_parser("eval-merge", help="join `ffan eval --num-shards` parts of a set")
    em.add_argument("dirs", nargs="+", help="OUT/SET-METHOD (its shard-*/ parts are joined)")
    em.add_argument("--goals-dir", default="datasets/goals")
    em.set_defaults(func=_eval_merge)

    pp = sub.add_parser("paper", help="the paper's experiments (experiments/paper.py)")
    pp.add_argument(
        "name", help="table1, fig5, table2, fig6, multistep, qualitative (comma list), or all"
    )
    pp.add_argument("--config", default="paper", help="experiments/NAME.py or a path")
    pp.add_argument("--out", default="results/paper")
    pp.add_argument("--ckpt", default=None, help="FFAN checkpoint (default from the config)")
    pp.add_argument("--ffn-ckpt", default=None, help="FFN checkpoint (default from the config)")
    pp.add_argument(
        "--ffn-procedural-ckpt",
        default=None,
        help="FFN trained on procedural folds too, method ffn-procedural (default from the config)",
    )
    pp.add_argument("--goals-dir", default=None)
    pp.add_argument("--workers", type=int, default=None, help="simulator processes (all cores)")
    pp.add_argument("--limit", type=int, default=None, help="only the first N goals of each set")
    pp.add_argument("--fresh", action="store_true", help="rerun cached evaluations")
    pp.set_defaults(func=_paper)
