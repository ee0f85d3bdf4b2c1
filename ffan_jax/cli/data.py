"""`ffan data`, `ffan goals`, `ffan render-fold` and `ffan sim-sweep`: the simulator's data."""

from __future__ import annotations

import json
import os
import sys

from ffan_jax.cli.common import add_sim_args, sim_overrides


def _data(args) -> None:
    from ffan_jax.data.cache import experiment_dataset
    from ffan_jax.data.generate import generate
    from ffan_jax.data.validate import check_dataset

    if args.config:  # the experiment's dataset, in the cache when its data.dir is "cache"
        from ffan_jax.config import load_config

        cfg, out = experiment_dataset(load_config(args.config))
        print(f"ffan data: {args.config} dataset at {out}", file=sys.stderr)
    else:
        from ffan_jax.data.generate import DataConfig

        sizes = {
            k: getattr(args, k) for k in ("train", "val", "test") if getattr(args, k) is not None
        }
        given = {
            k: getattr(args, k)
            for k in ("seed", "grid", "episodes_per_shard", "depth_size")
            if getattr(args, k) is not None
        }
        cfg = DataConfig(episodes={**DataConfig().episodes, **sizes}, **given)
        out = args.out
    if args.action == "validate":
        print(json.dumps(check_dataset(out), indent=1))
        return
    totals = generate(
        cfg,
        out,
        splits=tuple(args.splits.split(",")),
        shard_index=args.shard_index,
        num_shards=args.num_shards,
        workers=args.workers,
        progress=True,
    )
    print(json.dumps(totals))


def _render_fold(args) -> None:
    from ffan_jax.sim.cloth import ClothConfig
    from ffan_jax.sim.render import render_fold

    print(json.dumps(render_fold(args.out, fold=args.fold, cfg=ClothConfig(grid=args.grid))))


def _goals(args) -> None:
    from ffan_jax.data.goals import GOAL_SETS, build_goal_sets
    from ffan_jax.data.show import show_goal_set

    if args.action == "build":
        sets = tuple(args.sets.split(",")) if args.sets else GOAL_SETS
        print(json.dumps(build_goal_sets(args.dir, grid=args.grid, sets=sets, progress=True)))
    else:
        count = show_goal_set(os.path.join(args.dir, f"{args.set}.npz"), args.out)
        print(json.dumps({"out": args.out, "goals": count}))


def _sim_sweep(args) -> None:
    from ffan_jax.data.stability import run_sweep

    res = run_sweep(
        args.actions,
        grid=args.grid,
        seed=args.seed,
        workers=args.workers or os.cpu_count() or 1,
        sim_overrides=sim_overrides(args),
        shards=args.shards,
        out=args.out,
    )
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))


def add(sub) -> None:
    r = sub.add_parser("render-fold", help="picture of a fold: before, mid-air, after")
    r.add_argument("--out", default="fold.png")
    r.add_argument("--fold", choices=["half", "diagonal"], default="half")
    r.add_argument("--grid", type=int, default=25)
    r.set_defaults(func=_render_fold)

    d = sub.add_parser("data", help="fold dataset: generate (resumable) or validate")
    d.add_argument("action", choices=["generate", "validate"])
    d.add_argument("--out", default="datasets/folds")
    d.add_argument(
        "--config",
        default=None,
        help="an experiment's dataset (its data section; the size flags and --out are ignored)",
    )
    mine = "(default: the generator's, ffan_jax.data.generate.DataConfig)"
    d.add_argument("--seed", type=int, default=None, help=mine)
    d.add_argument("--grid", type=int, default=None, help=mine)
    d.add_argument("--train", type=int, default=None, help=f"training episodes {mine}")
    d.add_argument("--val", type=int, default=None, help=f"validation episodes {mine}")
    d.add_argument("--test", type=int, default=None, help=f"test episodes {mine}")
    d.add_argument("--episodes-per-shard", type=int, default=None, help=mine)
    d.add_argument("--depth-size", type=int, default=None, help=f"depth images (px) {mine}")
    d.add_argument("--splits", default="train,val,test")
    d.add_argument("--shard-index", type=int, default=0)
    d.add_argument("--num-shards", type=int, default=1)
    d.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    d.set_defaults(func=_data)

    sw = sub.add_parser("sim-sweep", help="simulator stability: random actions, folded states")
    sw.add_argument("--actions", type=int, default=1000)
    sw.add_argument("--grid", type=int, default=25)
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    sw.add_argument("--out", default="results/stability.json", help="summary and per-action rows")
    sw.add_argument(
        "--shards",
        default="cache",
        metavar="DIR",
        help="where each finished task's rows are kept, so that a rerun resumes: 'cache' (the "
        "default) is FFAN_HOME/sweeps/sweep-HASH, keyed by the seed, grid and simulator "
        "settings; 'none' keeps nothing",
    )
    add_sim_args(sw, "the sweep")
    sw.set_defaults(func=_sim_sweep)

    g = sub.add_parser("goals", help="evaluation goal sets: build them, or draw one")
    g.add_argument("action", choices=["build", "show"])
    g.add_argument("--dir", default="datasets/goals")
    g.add_argument("--grid", type=int, default=25)
    g.add_argument("--sets", default=None, help="build: comma-separated subset")
    g.add_argument("--set", default="aligned", help="show: which set")
    g.add_argument("--out", default="goals.png")
    g.set_defaults(func=_goals)
