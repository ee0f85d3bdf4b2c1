"""`ffan bench NAME`: one sub-command per benchmark, each printing ratios against its reference
(measured in the same run), with only its own flags."""

from __future__ import annotations

import json
import sys

from ffan_jax.cli.common import (
    add_alignment_args,
    add_sim_args,
    print_row,
    row_text,
    sim_overrides,
)


def _sim(args) -> None:
    from tqdm import tqdm

    from ffan_jax.sim.bench import bench_sim

    overrides = sim_overrides(args)
    grids = [int(g) for g in args.grids.split(",")]
    sc = {"on": (True,), "off": (False,), "both": (True, False)}[args.self_collision]
    total = len(grids) * len(sc) * (args.repeats + 1)
    with tqdm(total=total, desc="bench sim", unit="fold", file=sys.stderr) as bar:
        for row in bench_sim(
            grids=grids,
            repeats=args.repeats,
            workers=args.workers,
            self_collision=sc,
            reference=not args.no_reference,
            progress=lambda: bar.update(1),
            sim_overrides=overrides,
        ):
            tqdm.write(row_text(row, args.json, lists=True))


def _data(args) -> None:
    from ffan_jax.data.bench import bench_data

    row = bench_data(
        episodes=args.episodes, workers=args.workers, sim_overrides=sim_overrides(args)
    )
    print_row(row, args.json, lists=True)


def _procedural(args) -> None:
    from ffan_jax.data.bench import bench_procedural

    row = bench_procedural(
        batch_size=args.batch_size,
        repeats=args.repeats,
        rotate_fraction=args.rotate_fraction,
        reference=not args.no_reference,
    )
    print_row(row, args.json)


def _train(args) -> None:
    from ffan_jax.train.bench import bench_train

    for row in bench_train(
        sides=[int(g) for g in args.sides.split(",")],
        query_block=args.query_block,
        repeats=args.repeats,
        peer=not args.no_reference,
        devices=args.devices,
        edge_features=args.edge_features,
    ):
        print_row(row, args.json, lists=True)


def _ransac(args) -> None:
    from ffan_jax.align.bench import bench_ransac

    for row in bench_ransac(
        n=args.points,
        hypotheses=[int(m) for m in args.hypotheses.split(",")],
        eps=args.eps,
        repeats=args.repeats,
        open3d=not args.no_reference,
    ):
        print_row(row, args.json)


def _shape(args) -> None:
    from ffan_jax.align.bench import bench_shape

    for row in bench_shape(
        n=args.points, grids=[int(g) for g in args.grids.split(",")], repeats=args.repeats
    ):
        print_row(row, args.json)


def _policy(args) -> None:
    from ffan_jax.eval.bench import bench_camera_policy, bench_policy

    if args.input == "camera":
        given = {
            "first_pass": args.first_pass,
            "search_place": args.search_place,
            "search_points": args.search_points,
            "shape_rounds": args.shape_rounds,
            "shape_grid": args.shape_grid,
            "search_batch": args.search_batch,
            "fit_turns": args.fit_turns,
            "pick_reach": args.pick_reach,
            "place_fit": args.place_fit,
        }
        overrides = {k: v for k, v in given.items() if v is not None}
        row = bench_camera_policy(ckpt=args.ckpt, repeats=args.repeats, overrides=overrides)
        print_row(row, args.json)
        return

    row = bench_policy(
        ckpt=args.ckpt,
        repeats=args.repeats,
        batch=args.policy_batch,
        first_pass=args.first_pass,
        shape_rounds=args.shape_rounds,
        search_place=args.search_place,
        shape_grid=args.shape_grid,
        search_batch=args.search_batch,
    )
    print_row(row, args.json)


def _scaling(args) -> None:
    from ffan_jax.eval.scaling import bench_scaling

    print(json.dumps(bench_scaling(out=args.out), indent=None if args.json else 1))


def _ffn(args) -> None:
    from ffan_jax.baselines.ffn.bench import bench_ffn

    for row in bench_ffn():
        print_row(row, args.json)


def add(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks that print ratios against their references")
    benches = b.add_subparsers(dest="bench", required=True, metavar="NAME")

    def bench(name: str, fn, help: str, reference: str | None = None):
        p = benches.add_parser(name, help=help)
        p.add_argument("--json", action="store_true", help="one JSON object per line")
        if reference:
            p.add_argument("--no-reference", action="store_true", help=f"skip {reference}")
        p.set_defaults(func=fn)
        return p

    p = bench("sim", _sim, "folds/s of the simulator by grid", "the reference configuration")
    p.add_argument("--grids", default="25,47", help="comma-separated grid sizes")
    p.add_argument("--repeats", type=int, default=3, help="timed folds per setting")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--self-collision", choices=["on", "off", "both"], default="on")
    add_sim_args(p, "the folds measured")

    p = bench("data", _data, "samples/s of the data generator against the legacy simulator")
    p.add_argument("--episodes", type=int, default=8, help="episodes per timed run")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    add_sim_args(p, "the data measured (the defaults are measured beside it)")

    p = bench("procedural", _procedural, "procedural folds/s", "the NumPy reference")
    p.add_argument("--batch-size", type=int, default=1024, help="samples per call")
    p.add_argument("--repeats", type=int, default=20, help="timed calls")
    p.add_argument(
        "--rotate-fraction",
        type=float,
        default=None,
        help="share of rotated (relabelled) goals (default: the generator's, 0)",
    )

    p = bench("train", _train, "FlowNet train samples/s", "the PyTorch + PyG peer")
    p.add_argument("--sides", default="25,40", help="cloth sides")
    p.add_argument("--query-block", type=int, default=125, help="attention query block")
    p.add_argument("--repeats", type=int, default=3, help="timed processes per setting")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="host devices for data parallelism (default: one per core)",
    )
    p.add_argument(
        "--edge-features",
        action="store_true",
        help="FlowNet with relative-position edge features, timed against the plain one",
    )

    p = bench("ransac", _ransac, "RANSAC calls/s by hypotheses", "Open3D")
    p.add_argument("--points", type=int, default=1600, help="N")
    p.add_argument("--hypotheses", default="1000,4096,10000", help="M values")
    p.add_argument("--eps", type=float, default=0.01, help="inlier threshold (m)")
    p.add_argument("--repeats", type=int, default=30, help="timed calls")

    p = bench(
        "shape", _shape, "the shape registration on the kernel field's grid against the exact sum"
    )
    p.add_argument("--points", type=int, default=1000, help="N")
    p.add_argument("--grids", default="64,128", help="grid nodes a side, comma-separated")
    p.add_argument("--repeats", type=int, default=20, help="timed calls")

    p = bench("policy", _policy, "the jitted policy call, single and batched")
    p.add_argument(
        "--input",
        choices=("mesh", "camera"),
        default="mesh",
        help="the mesh policy, or the policy on camera clouds (single calls; docs/camera.md)",
    )
    p.add_argument("--ckpt", default=None, help="checkpoint (default: random weights)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls")
    p.add_argument(
        "--policy-batch",
        type=int,
        default=16,
        help="scenes per batched call (vmap, lax.map); 0 = the single call only",
    )
    add_alignment_args(p, "")
    p.add_argument(
        "--search-points",
        type=int,
        default=None,
        help="--input camera, --first-pass search: points per cloud of the first pass (the "
        "search's candidates and refinements; the identity check runs on the full clouds; "
        "default: the checkpoint's camera_policy.json, or all)",
    )
    p.add_argument(
        "--fit-turns",
        type=int,
        default=None,
        help="--input camera: turned fits tried (default: the checkpoint's camera_policy.json)",
    )
    p.add_argument(
        "--pick-reach",
        type=float,
        default=None,
        help="--input camera: picks moved out to the cloth's edge by this (default: the "
        "checkpoint's camera_policy.json)",
    )
    p.add_argument(
        "--place-fit",
        type=int,
        default=None,
        help="--input camera: places by the rigid fit of this many points' flow (default: the "
        "checkpoint's camera_policy.json)",
    )

    p = bench("scaling", _scaling, "data-parallel training and evaluation by device count")
    p.add_argument("--out", default="results/scaling", help="JSON and plot go here")

    bench("ffn", _ffn, "the FFN baseline's rasteriser against MuJoCo, and its train step")
