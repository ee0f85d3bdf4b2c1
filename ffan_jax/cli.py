"""The `ffan` command: thin wrappers over library functions.

User errors (bad arguments, missing files, invalid input) print one line and exit 2; they never
show a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from ffan_jax import cache

# `PolicyConfig.search_place`'s and `search_score`'s values (kept here so that `ffan --help`
# imports no JAX; a test checks that they match).
SEARCH_PLACES = ("centroid", "box", "edges", "outline")
SEARCH_SCORES = ("inliers", "shape", "chamfer", "shape-chamfer")


def _cmd_bench(args) -> None:
    if (args.sets or args.legacy) and args.what not in ("sim", "data"):
        raise ValueError(f"--set and --legacy apply to bench sim and bench data, not {args.what}")
    if args.what == "sim":
        from tqdm import tqdm

        from ffan_jax.sim.bench import bench_sim

        overrides = _sim_overrides(args)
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
                if args.json:
                    tqdm.write(json.dumps(row))
                else:
                    tqdm.write(
                        " ".join(
                            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                            for k, v in row.items()
                        )
                    )
    elif args.what == "train":
        from ffan_jax.train.bench import bench_train

        sides = [int(g) for g in args.sides.split(",")]
        for row in bench_train(
            sides=sides,
            query_block=args.query_block,
            repeats=args.repeats,
            peer=not args.no_reference,
            devices=args.devices,
            edge_features=args.edge_features,
        ):
            print(
                json.dumps(row)
                if args.json
                else " ".join(
                    f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                ),
                flush=True,
            )
    elif args.what == "ransac":
        from ffan_jax.align.bench import bench_ransac

        for row in bench_ransac(
            n=args.points,
            hypotheses=[int(m) for m in args.hypotheses.split(",")],
            eps=args.eps,
            repeats=args.repeats if args.repeats != 3 else 30,
            open3d=not args.no_reference,
        ):
            _print_row(row, args.json)
    elif args.what == "ffn":
        from ffan_jax.train.ffn_bench import bench_ffn

        for row in bench_ffn():
            _print_row(row, args.json)
    elif args.what == "scaling":
        from ffan_jax.eval.scaling import bench_scaling

        res = bench_scaling(out=args.out)
        print(json.dumps(res, indent=None if args.json else 1))
    elif args.what == "policy":
        from ffan_jax.eval.bench import bench_policy

        _print_row(
            bench_policy(
                ckpt=args.ckpt,
                repeats=args.repeats if args.repeats != 3 else 20,
                batch=args.policy_batch,
                first_pass=args.first_pass,
                shape_rounds=args.shape_rounds,
                search_place=args.search_place,
            ),
            args.json,
        )
    elif args.what == "procedural":
        from ffan_jax.data.bench import bench_procedural

        _print_row(
            bench_procedural(
                batch_size=args.batch_size,
                repeats=args.repeats if args.repeats != 3 else 20,
                rotate_fraction=args.rotate_fraction,
                reference=not args.no_reference,
            ),
            args.json,
        )
    elif args.what == "data":
        from ffan_jax.data.bench import bench_data

        row = bench_data(
            episodes=args.episodes, workers=args.workers, sim_overrides=_sim_overrides(args)
        )
        print(
            json.dumps(row)
            if args.json
            else " ".join(
                f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
            )
        )
    else:  # argparse restricts choices
        raise AssertionError(args.what)


def _print_row(row: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(row), flush=True)
    else:
        print(
            " ".join(
                f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                for k, v in row.items()
                if not isinstance(v, list)
            ),
            flush=True,
        )


def _cmd_eval(args) -> None:
    from tqdm import tqdm

    from ffan_jax.data.goals import GOAL_SETS, load_goal_set
    from ffan_jax.eval.closed_loop import METHODS, evaluate, format_table, write_results

    sets = list(GOAL_SETS) if args.set == "all" else args.set.split(",")
    methods = list(METHODS) if args.method == "all" else args.method.split(",")
    for s in sets:
        if s not in GOAL_SETS:
            raise ValueError(f"unknown goal set {s!r}; choose from {list(GOAL_SETS)} or all")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {list(METHODS)} or all")
    ckpts = {m: args.ffn_ckpt if m == "ffn" else args.ckpt for m in methods}
    for c in set(ckpts.values()):
        if not os.path.isdir(c):
            raise FileNotFoundError(f"checkpoint directory {c} not found")
    from ffan_jax.align.ransac import RansacConfig

    overrides = {"ransac": RansacConfig(hypotheses=args.hypotheses, eps=args.eps, in_plane=True)}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.first_pass is not None:
        overrides["first_pass"] = args.first_pass
    if args.search_angles is not None:
        overrides["search_angles"] = args.search_angles
    if args.shape_rounds is not None:
        overrides["shape_rounds"] = args.shape_rounds
    if args.search_place is not None:
        overrides["search_place"] = args.search_place
    if args.shape_static is not None:
        overrides["shape_static"] = args.shape_static
    if args.search_score is not None:
        overrides["search_score"] = args.search_score
    if args.keep_identity is not None:
        overrides["keep_identity"] = args.keep_identity == "on"
    if args.identity_tolerance is not None:
        overrides["identity_tolerance"] = args.identity_tolerance
    if args.shape_guard is not None:
        overrides["shape_guard"] = args.shape_guard == "on"
    if args.turns is not None:
        overrides["turns"] = args.turns
    if args.flow_average is not None:
        overrides["flow_average"] = args.flow_average
    if args.pick_average is not None:
        overrides["pick_average"] = args.pick_average
    if args.pick_combine is not None:
        overrides["pick_combine"] = args.pick_combine
    summaries = []
    for s in sets:
        gs = load_goal_set(os.path.join(args.goals_dir, f"{s}.npz"))
        g = len(gs.names) if args.limit is None else min(args.limit, len(gs.names))
        total = int(gs.num_steps[:g].sum())
        for m in methods:
            with tqdm(total=total, desc=f"eval {s} {m}", unit="action", file=sys.stderr) as bar:
                res = evaluate(
                    s,
                    ckpts[m],
                    m,
                    goals_dir=args.goals_dir,
                    workers=args.workers,
                    limit=args.limit,
                    seed=args.seed,
                    progress=bar.update,
                    policy_overrides=overrides,
                    shard_index=args.shard_index,
                    num_shards=args.num_shards,
                )
            out = os.path.join(args.out, f"{s}-{m}")
            if args.num_shards > 1:  # join later with `ffan eval-merge OUT/SET-METHOD`
                out = os.path.join(out, f"shard-{args.shard_index}-of-{args.num_shards}")
            paths = write_results(res, out)
            summaries.append(res.summary)
            tqdm.write(f"wrote {paths['csv']}, {paths['summary']}, {paths['figure']}", sys.stderr)
    print(format_table(summaries))


def _cmd_eval_merge(args) -> None:
    import glob

    from ffan_jax.eval.closed_loop import format_table, merge_results

    summaries = []
    for d in args.dirs:
        parts = sorted(glob.glob(os.path.join(d, "shard-*-of-*")))
        if not parts:
            raise FileNotFoundError(f"no shard-*-of-* parts under {d}")
        paths = merge_results(parts, d, args.goals_dir)
        with open(paths["summary"]) as f:
            summaries.append(json.load(f))
    print(format_table(summaries))


def _cmd_paper(args) -> None:
    from ffan_jax.eval.paper import EXPERIMENTS, run_experiment
    from ffan_jax.train.config import load_config

    cfg = load_config(args.config)
    for key in ("ckpt", "ffn_ckpt", "ffn_procedural_ckpt", "goals_dir"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    names = list(EXPERIMENTS) if args.name == "all" else args.name.split(",")
    for n in names:
        if n not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {n!r}; choose from {list(EXPERIMENTS)} or all")
    for n in names:
        out = run_experiment(
            n, cfg, args.out, workers=args.workers, limit=args.limit, fresh=args.fresh
        )
        print(out["text"] + "\n", flush=True)
        print(
            f"wrote {out['table']}" + (f", {out['figure']}" if out["figure"] else ""),
            file=sys.stderr,
        )


def _int_list(text: str, flag: str) -> list[int]:
    """'1,2,3' -> [1, 2, 3]; positive integers only."""
    try:
        out = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} wants comma-separated integers, got {text!r}") from None
    if not out or min(out) < 1:
        raise ValueError(f"{flag} wants positive integers, got {text!r}")
    return out


def _cmd_bundle(args) -> None:
    from ffan_jax.train.bundle import bundle_run

    ks = _int_list(args.choose_k, "--choose-k") if args.choose_k else None
    if args.choose_alignment and not ks:
        raise ValueError("--choose-alignment needs --choose-k (the alignment is chosen at that K)")
    if args.keep_identity and not ks:
        raise ValueError("--keep-identity needs --choose-k (it is written to policy.json)")
    if args.choose_flow_average and not ks:
        raise ValueError("--choose-flow-average needs --choose-k (it is chosen with K)")
    if args.identity_tolerance is not None and not ks:
        raise ValueError("--identity-tolerance needs --choose-k (it is written to policy.json)")
    if (args.pick_average is not None or args.pick_combine is not None) and not ks:
        raise ValueError("--pick-average and --pick-combine need --choose-k (policy.json)")
    if (args.alignment_on != "val" or args.alignment_samples is not None) and not (
        args.choose_alignment
    ):
        raise ValueError("--alignment-on and --alignment-samples need --choose-alignment")
    if args.alignment_samples is not None and args.alignment_on != "procedural":
        raise ValueError(
            "--alignment-samples counts procedural folds: with --alignment-on procedural"
        )
    if args.alignment_samples is not None and args.alignment_samples < 1:
        raise ValueError(f"--alignment-samples must be >= 1, got {args.alignment_samples}")
    steps = bundle_run(
        args.run_dir,
        args.out,
        choose_k=ks,
        choose_alignment_too=args.choose_alignment,
        keep_identity=args.keep_identity,
        choose_flow_average=args.choose_flow_average,
        alignment_source=args.alignment_on,
        alignment_samples=args.alignment_samples,
        identity_tolerance=args.identity_tolerance,
        pick_average=args.pick_average,
        pick_combine=args.pick_combine,
    )
    out = {"out": args.out, "steps": steps}
    if ks:
        with open(os.path.join(args.out, "policy.json")) as f:
            out["policy"] = {
                k: v for k, v in json.load(f).items() if not k.startswith("_validation")
            }
    print(json.dumps(out))


def _cmd_render_fold(args) -> None:
    from ffan_jax.sim.cloth import ClothConfig
    from ffan_jax.sim.render import render_fold

    out = render_fold(args.out, fold=args.fold, cfg=ClothConfig(grid=args.grid))
    print(json.dumps(out))


def _cmd_goals(args) -> None:

    from tqdm import tqdm

    from ffan_jax.data.goals import GOAL_SETS, build_goal_sets, scripted_goals

    if args.action == "build":
        sets = tuple(args.sets.split(",")) if args.sets else GOAL_SETS
        total = len(scripted_goals(args.grid)) + (4 if "multistep" in sets else 0)
        with tqdm(total=total, desc="goals build", unit="goal", file=sys.stderr) as bar:
            paths = build_goal_sets(
                args.dir, grid=args.grid, sets=sets, progress=lambda: bar.update(1)
            )
        print(json.dumps(paths))
    else:
        from ffan_jax.data.show import show_goal_set

        count = show_goal_set(os.path.join(args.dir, f"{args.set}.npz"), args.out)
        print(json.dumps({"out": args.out, "goals": count}))


def _cmd_data(args) -> None:
    from ffan_jax.data.generate import DataConfig, generate

    if args.config:  # the experiment's dataset, in the cache when its data.dir is "cache"
        from ffan_jax.train.config import load_config

        ecfg = cache.resolve_data_dir(load_config(args.config))
        args.out = ecfg["data"]["dir"]
        dcfg = cache.data_config(ecfg["data"])
        args.seed, args.grid = dcfg.seed, dcfg.grid
        args.train, args.val, args.test = (dcfg.episodes[k] for k in ("train", "val", "test"))
        args.episodes_per_shard, args.depth_size = dcfg.episodes_per_shard, dcfg.depth_size
        action, sim = dcfg.action, dcfg.sim
        print(f"ffan data: {args.config} dataset at {args.out}", file=sys.stderr)
    else:
        action, sim = DataConfig().action, {}

    if args.action == "validate":
        from ffan_jax.data.validate import validate_dataset

        report = validate_dataset(args.out)
        print(json.dumps(report, indent=1))
        if not report["ok"]:
            names = ", ".join(report["bad"]) or "none"
            raise ValueError(
                f"dataset {args.out} failed validation: bad shards: {names}; "
                f"{report['shards']}/{report['expected_shards']} shards present"
            )
        return
    import time

    from tqdm import tqdm

    cfg = DataConfig(
        seed=args.seed,
        grid=args.grid,
        episodes={"train": args.train, "val": args.val, "test": args.test},
        episodes_per_shard=args.episodes_per_shard,
        depth_size=args.depth_size,
        action=action,
        sim=sim,
    )
    splits = tuple(args.splits.split(","))
    t0 = time.perf_counter()
    with tqdm(desc="data generate", unit="shard", file=sys.stderr) as bar:
        count = {"samples": 0}

        def tick(res):
            count["samples"] += res["samples"]
            rate = count["samples"] / (time.perf_counter() - t0)
            bar.set_postfix(samples=count["samples"], samples_per_s=f"{rate:.2f}")
            bar.update(1)

        def plan(todo, done):
            bar.reset(total=todo)
            bar.set_description(f"data generate ({done} shards already done)")

        totals = generate(
            cfg,
            args.out,
            splits=splits,
            shard_index=args.shard_index,
            num_shards=args.num_shards,
            workers=args.workers,
            progress=tick,
            plan=plan,
        )
    totals["seconds"] = time.perf_counter() - t0
    print(json.dumps(totals))


def _cmd_train(args) -> None:
    if args.host_devices > 1:  # before jax is first imported: one CPU device per core
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={args.host_devices}"
        )
    from ffan_jax.train.config import apply_overrides, load_config
    from ffan_jax.train.parallel import init_distributed, scale_for_devices
    from ffan_jax.train.trainer import (
        FLOW_STAGE,
        FLOWNET_STAGES,
        STAGES,
        procedural_only,
        reuse_stage,
        train_stage,
    )

    if args.distributed or args.coordinator is not None:
        init_distributed(
            args.coordinator, args.num_processes, args.process_id, timeout_s=args.dist_timeout
        )
    cfg = apply_overrides(load_config(args.config), args.set)
    stages = [s for s in STAGES if s in cfg] if args.stage == "all" else [args.stage]
    if args.stage not in ("all", *cfg):
        raise ValueError(f"config {cfg['name']} has no {args.stage} stage")
    if args.scale_batch:
        import jax

        cfg = scale_for_devices(cfg, stages, jax.device_count())
    run = args.run_dir or cache.run_dir(cfg)  # FFAN_HOME/runs/NAME-HASH by default
    cfg = cache.resolve_data_dir(cfg)
    needs_data = [s for s in stages if not (s in FLOWNET_STAGES and procedural_only(cfg[s]))]
    if needs_data and not os.path.exists(os.path.join(cfg["data"]["dir"], "config.json")):
        raise FileNotFoundError(
            f"no dataset at {cfg['data']['dir']}; run `make data` (or "
            "`make train`, which generates it first)"
        )
    if needs_data:  # a dataset made by another simulator than today's is refused
        from ffan_jax.data.generate import DataConfig, check_simulator

        with open(os.path.join(cfg["data"]["dir"], "config.json")) as f:
            check_simulator(cfg["data"]["dir"], DataConfig.from_json(json.load(f)))
    if not args.run_dir:  # linked from runs/NAME in the working directory
        _link(os.path.join("runs", cfg["name"]), run)
    out = {"run_dir": run}
    for item in args.reuse:
        stage, sep, src = item.partition("=")
        if not sep or stage not in cfg or stage not in STAGES:
            raise ValueError(f"--reuse wants STAGE=DIR with a stage of this config, got {item!r}")
        dst = os.path.join(run, stage)
        if not os.path.isdir(os.path.join(dst, "checkpoints")):  # already there on a rerun
            print(f"reusing {stage} from {src} (step {reuse_stage(src, cfg, dst, stage)})")
    for stage in stages:
        init = cfg[stage].get("init")
        out[stage] = train_stage(
            cfg,
            os.path.join(run, stage),
            stage,
            resume=args.resume or any(r.startswith(stage + "=") for r in args.reuse),
            flownet_dir=os.path.join(run, FLOW_STAGE.get(stage, "flownet")),
            init_dir=os.path.join(run, init) if init else None,
        )
    print(json.dumps(out))


def _align_flownet_dir(run_dir: str, choice: str) -> str | None:
    """--align-flownet: 'none', 'auto' (RUN_DIR's sibling align_flownet/ if present) or a
    directory, which must exist."""
    if choice == "none":
        return None
    if choice == "auto":
        sibling = os.path.join(os.path.dirname(os.path.normpath(run_dir)), "align_flownet")
        return sibling if os.path.isdir(sibling) else None
    if not os.path.isdir(choice):
        raise FileNotFoundError(f"--align-flownet {choice}: no such directory")
    return choice


def _cmd_flow_eval(args) -> None:
    from ffan_jax.train.goal_eval import goal_set_flow_error

    ks = [int(k) for k in args.k.split(",")]
    if min(ks) < 1:
        raise ValueError(f"--k values must be >= 1, got {args.k}")
    rows = goal_set_flow_error(
        args.run_dir,
        ks,
        args.goals,
        ransac=not args.no_ransac,
        search=args.search,
        shape_rounds=args.shape_rounds,
        search_place=args.search_place,
        align_dir=_align_flownet_dir(args.run_dir, args.align_flownet),
        flow_average=args.flow_average,
    )
    for row in rows:
        print(json.dumps(row), flush=True)


def _add_alignment_args(parser, what: str) -> None:
    """--first-pass, --search-place and --shape-rounds (FFAN's estimated alignment), for `eval`
    and `bench`;
    None keeps the checkpoint's policy.json (or the PolicyConfig default)."""
    parser.add_argument(
        "--first-pass",
        choices=["flow", "search"],
        default=None,
        help=what + "the alignment's first pass: one flow to the goal as given (the paper) "
        "or a rotation search (default: the checkpoint's, or flow)",
    )
    parser.add_argument(
        "--search-place",
        choices=SEARCH_PLACES,
        default=None,
        help=what + "where the rotation search puts each turned goal: its centroid, also its "
        "bounding box's centre, or more bounding-box placements (default: the checkpoint's, "
        "or centroid)",
    )
    parser.add_argument(
        "--shape-rounds",
        type=int,
        default=None,
        help=what + "shape-registration rounds after the first pass (default: the "
        "checkpoint's, or 0)",
    )


def _link(link: str, target: str) -> None:
    """Point the symlink `link` at `target` (a real directory there is left alone). The new
    link is made beside it and renamed over it, so two runs of one config name started
    together (two A/B arms) do not fail on each other's link: the last one started wins."""
    if os.path.islink(link):
        if os.readlink(link) == target:
            return
    elif os.path.exists(link):
        print(f"ffan: {link} is a directory, not a link; left as it is", file=sys.stderr)
        return
    os.makedirs(os.path.dirname(link) or ".", exist_ok=True)
    tmp = f"{link}.{os.getpid()}.tmp"
    if os.path.lexists(tmp):
        os.remove(tmp)
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _cmd_plot_train(args) -> None:
    from ffan_jax.train.plot import compare_runs, plot_run
    from ffan_jax.train.trainer import STAGES

    if args.compare:
        if not args.out:
            raise ValueError("--compare needs --out PNG")
        print(json.dumps({"plots": [compare_runs(args.run_dir, args.out, args.compare)]}))
        return
    if len(args.run_dir) > 1:
        raise ValueError("several run directories need --compare KEY")
    run_dir = args.run_dir[0]
    outs = []
    for d in [run_dir, *(os.path.join(run_dir, s) for s in STAGES)]:
        if os.path.exists(os.path.join(d, "metrics.jsonl")):
            outs.append(plot_run(d))
    if not outs:
        raise FileNotFoundError(f"no metrics.jsonl under {run_dir}")
    print(json.dumps({"plots": outs}))


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, like every other user error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _sim_overrides(args) -> dict:
    """`ClothConfig` overrides from --legacy (the simulator before issue 15's stability
    settings became the defaults) and the --set items, which take precedence."""
    from ffan_jax.sim.cloth import LEGACY_OVERRIDES, config_overrides

    return {**(LEGACY_OVERRIDES if args.legacy else {}), **config_overrides(args.sets)}


def _cmd_sim_sweep(args) -> None:
    from tqdm import tqdm

    from ffan_jax.cache import config_hash, ffan_home
    from ffan_jax.sim.stability import stability_sweep, sweep_key

    if args.actions < 1:
        raise ValueError(f"--actions must be >= 1, got {args.actions}")
    overrides = _sim_overrides(args)
    workers = args.workers or os.cpu_count() or 1
    shards = args.shards
    if shards == "cache":
        key = sweep_key(grid=args.grid, seed=args.seed, sim_overrides=overrides)
        shards = os.path.join(ffan_home(), "sweeps", f"sweep-{config_hash(key)}")
    elif shards == "none":
        shards = None
    if shards is not None:
        print(f"sim-sweep: task shards in {shards} (rerun to resume)", file=sys.stderr)
    with tqdm(total=args.actions, desc="sim-sweep", unit="action", file=sys.stderr) as bar:
        res = stability_sweep(
            args.actions,
            grid=args.grid,
            seed=args.seed,
            workers=workers,
            progress=bar.update,
            sim_overrides=overrides,
            shard_dir=shards,
        )
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ffan", description="FabricFlowAlignNet in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="benchmarks that print ratios against their references")
    b.add_argument(
        "what",
        choices=["sim", "data", "procedural", "train", "ransac", "policy", "scaling", "ffn"],
    )
    b.add_argument("--out", default="results/scaling", help="scaling: JSON and plot go here")
    b.add_argument("--points", type=int, default=1600, help="ransac: N")
    b.add_argument("--hypotheses", default="1000,4096,10000", help="ransac: M values")
    b.add_argument("--eps", type=float, default=0.01, help="ransac: inlier threshold (m)")
    b.add_argument("--ckpt", default=None, help="policy: checkpoint (default random weights)")
    b.add_argument("--sides", default="25,40", help="train: cloth sides")
    b.add_argument("--query-block", type=int, default=125, help="train: attention query block")
    b.add_argument(
        "--devices",
        type=int,
        default=None,
        help="train: host devices for data parallelism (default: one per core)",
    )
    b.add_argument("--json", action="store_true", help="one JSON object per line")
    b.add_argument("--grids", default="25,47", help="sim: comma-separated grid sizes")
    b.add_argument("--episodes", type=int, default=8, help="data: episodes per timed run")
    _add_alignment_args(b, "policy: ")
    b.add_argument("--batch-size", type=int, default=1024, help="procedural: samples per call")
    b.add_argument(
        "--policy-batch",
        type=int,
        default=16,
        help="policy: scenes per batched call (vmap, lax.map); 0 = the single call only",
    )
    b.add_argument(
        "--rotate-fraction",
        type=float,
        default=None,
        help="procedural: share of rotated (relabelled) goals (default: the generator's, 0)",
    )
    b.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="sim: timed folds; train: processes; ransac/policy/procedural: timed calls (30/20/20)",
    )
    b.add_argument("--workers", type=int, default=None, help="processes for folds/s (all cores)")
    b.add_argument("--self-collision", choices=["on", "off", "both"], default="on")
    b.add_argument(
        "--set",
        action="append",
        default=[],
        dest="sets",
        metavar="FIELD=V[,V...]",
        help="sim, data: a ClothConfig override for the folds or the data measured, e.g. --set "
        "solref=0.02,0.7 (data: the defaults are measured beside it)",
    )
    b.add_argument(
        "--legacy",
        action="store_true",
        help="sim, data: fold or make the data with the simulator before issue 15's stability "
        "settings became the defaults (ffan_jax.sim.LEGACY_OVERRIDES: no vertical drag, the "
        "cloth's own table contact, grasps that never slip, no sub-steps); --set items "
        "override them",
    )
    b.add_argument("--no-reference", action="store_true", help="skip the reference/peer")
    b.add_argument(
        "--edge-features",
        action="store_true",
        help="train: FlowNet with relative-position edge features, timed against the plain one",
    )
    b.set_defaults(func=_cmd_bench)

    r = sub.add_parser("render-fold", help="picture of a fold: before, mid-air, after")
    r.add_argument("--out", default="fold.png")
    r.add_argument("--fold", choices=["half", "diagonal"], default="half")
    r.add_argument("--grid", type=int, default=25)
    r.set_defaults(func=_cmd_render_fold)

    d = sub.add_parser("data", help="fold dataset: generate (resumable) or validate")
    d.add_argument("action", choices=["generate", "validate"])
    d.add_argument("--out", default="datasets/folds")
    d.add_argument(
        "--config",
        default=None,
        help="an experiment's dataset (its data section; the size flags and --out are ignored)",
    )
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--grid", type=int, default=25)
    d.add_argument("--train", type=int, default=2500, help="training episodes (3-5 samples each)")
    d.add_argument("--val", type=int, default=125)
    d.add_argument("--test", type=int, default=125)
    d.add_argument("--episodes-per-shard", type=int, default=8)
    d.add_argument("--depth-size", type=int, default=0, help="also store depth images (px)")
    d.add_argument("--splits", default="train,val,test")
    d.add_argument("--shard-index", type=int, default=0)
    d.add_argument("--num-shards", type=int, default=1)
    d.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    d.set_defaults(func=_cmd_data)

    t = sub.add_parser("train", help="train FlowNet and/or PickNet from an experiment config")
    t.add_argument("--config", default="default", help="experiments/NAME.py or a path")
    t.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config field, e.g. flownet.lr=3e-4 (repeatable)",
    )
    t.add_argument(
        "--stage",
        choices=["flownet", "align_flownet", "picknet", "ffn_flownet", "ffn_picknet", "all"],
        default="all",
        help="all: every stage the config has, flow stages first",
    )
    t.add_argument(
        "--reuse",
        action="append",
        default=[],
        metavar="STAGE=DIR",
        help="take STAGE, already trained, from DIR (a bundle's or another run's stage "
        "directory, e.g. flownet=checkpoints/ffan/flownet): its config must equal this "
        "config's for the stage and its step be the last; it is copied into the run and "
        "not trained again (repeatable)",
    )
    t.add_argument(
        "--run-dir",
        default=None,
        help="default $FFAN_HOME/runs/NAME-HASH (HASH of the config), linked from runs/NAME",
    )
    t.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    t.add_argument(
        "--host-devices",
        type=int,
        default=1,
        help="CPU devices for data-parallel steps of every stage (e.g. the core count)",
    )
    t.add_argument(
        "--scale-batch",
        action="store_true",
        help="keep batch_size per device: global batch and lr x device count (docs/scaling.md)",
    )
    t.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: jax.distributed.initialize from the cluster environment (e.g. SLURM)",
    )
    t.add_argument("--coordinator", default=None, help="multi-host: coordinator host:port")
    t.add_argument("--num-processes", type=int, default=None, help="multi-host: process count")
    t.add_argument("--process-id", type=int, default=None, help="multi-host: this process")
    t.add_argument(
        "--dist-timeout",
        type=int,
        default=30,  # parallel.DIST_TIMEOUT_S, not imported here to keep the CLI start fast
        metavar="S",
        help="multi-host: seconds to wait for the other processes to join, for a silent peer's "
        "heartbeat and at the exit barrier, before ending with an error (default 30)",
    )
    t.set_defaults(func=_cmd_train)

    fe = sub.add_parser(
        "flow-eval",
        help="a FlowNet's flow error on the goal sets' pairs, and RANSAC on the hard set, per K",
    )
    fe.add_argument("run_dir", help="a run's or a bundle's flownet/ directory")
    fe.add_argument("--k", default="1,2,3", help="iterations of Alg. 1, comma-separated")
    fe.add_argument("--goals", default="datasets/goals")
    fe.add_argument("--no-ransac", action="store_true", help="skip the hard-set RANSAC")
    fe.add_argument(
        "--search", action="store_true", help="also the rotation search's hard-set alignment"
    )
    fe.add_argument(
        "--shape-rounds",
        type=int,
        default=0,
        help="also each first pass's alignment refined by this many shape-registration rounds",
    )
    fe.add_argument(
        "--search-place",
        choices=SEARCH_PLACES,
        default="centroid",
        help="where the rotation search puts each turned goal (PolicyConfig.search_place)",
    )
    fe.add_argument(
        "--align-flownet",
        default="auto",
        help="an align_flownet stage for the alignment's first pass: a directory, 'none', or "
        "'auto' (the default: RUN_DIR's sibling align_flownet/ when there is one, as the "
        "policy uses a bundle's)",
    )
    fe.add_argument(
        "--flow-average",
        choices=("none", "half-turn", "mesh"),  # policy.FLOW_AVERAGES
        default="none",
        help="each pass's flow averaged over the mesh's symmetries (PolicyConfig.flow_average)",
    )
    fe.set_defaults(func=_cmd_flow_eval)

    bu = sub.add_parser(
        "bundle",
        help="copy a run's final checkpoints to a small bundle (RUN = --out: re-choose its "
        "policy.json only)",
    )
    bu.add_argument("run_dir", help="holds flownet/ and picknet/")
    bu.add_argument("--out", default="checkpoints/ffan")
    bu.add_argument(
        "--choose-k",
        default=None,
        metavar="K,K,...",
        help="write policy.json with the K (of these) with the lowest validation flow error",
    )
    bu.add_argument(
        "--choose-alignment",
        action="store_true",
        help="policy.json also gets the first pass and shape rounds that recover the most "
        "validation goals' rotations (within 2 deg)",
    )
    bu.add_argument(
        "--alignment-on",
        choices=("val", "procedural"),  # flow_eval.ALIGNMENT_SOURCES
        default="val",
        help="--choose-alignment: turn the validation split's goals (val) or held-out "
        "procedural folds' (procedural)",
    )
    bu.add_argument(
        "--alignment-samples",
        type=int,
        default=None,
        metavar="N",
        help="--alignment-on procedural: how many folds (152)",
    )
    bu.add_argument(
        "--keep-identity",
        action="store_true",
        help="policy.json also switches on keep_identity: a goal is kept as given when it "
        "explains the predicted shape at least as well as the alignment",
    )
    bu.add_argument(
        "--identity-tolerance",
        type=float,
        default=None,
        metavar="M",
        help="policy.json also gets identity_tolerance M (m): a fit that moves the goal by at "
        "most M (RMS) is not applied (experiments/tools/alignment_floor.py measures the floor)",
    )
    bu.add_argument(
        "--choose-flow-average",
        action="store_true",
        help="choose K together with the second pass's flow average (none, half-turn, mesh: "
        "PolicyConfig.flow_average) on the same validation flow error",
    )
    bu.add_argument(
        "--pick-average",
        choices=("none", "half-turn", "mesh"),  # policy.FLOW_AVERAGES
        default=None,
        help="policy.json also gets pick_average: the maps the PickNets run on",
    )
    bu.add_argument(
        "--pick-combine",
        choices=("mean", "best"),  # policy.PICK_COMBINES
        default=None,
        help="policy.json also gets pick_combine: the maps' logits averaged, or the surest map's "
        "picks kept",
    )
    bu.set_defaults(func=_cmd_bundle)

    pt = sub.add_parser("plot-train", help="draw a run's loss curves to PNG")
    pt.add_argument("run_dir", nargs="+", help="a run, or with --compare several stage dirs")
    pt.add_argument(
        "--compare",
        metavar="KEY",
        help="one plot of each stage dir's validation KEY (e.g. flow_error_mm); needs --out",
    )
    pt.add_argument("--out", help="--compare: the PNG to write")
    pt.set_defaults(func=_cmd_plot_train)

    e = sub.add_parser("eval", help="closed-loop evaluation of a checkpoint on goal sets")
    e.add_argument("--set", default="hard", help="aligned, easy, medium, hard, multistep, or all")
    e.add_argument(
        "--method",
        default="ffan",
        help="ffan, ffan-gt, ffan-noalign, ffan-gtflow (oracle flow), ffn (comma list), or all",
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
    _add_alignment_args(e, "FFAN: ")
    e.add_argument(
        "--search-angles", type=int, default=None, help="--first-pass search: candidates (24)"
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
        choices=("none", "half-turn", "mesh"),  # policy.FLOW_AVERAGES (not imported: jax)
        default=None,
        help="FFAN: average the second pass's flow over the cloth mesh's symmetries, 'mesh' "
        "(4 maps) or 'half-turn' (2) (PolicyConfig.flow_average; default: the checkpoint's, "
        "or none)",
    )
    e.add_argument(
        "--pick-average",
        choices=("none", "half-turn", "mesh"),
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
    e.set_defaults(func=_cmd_eval)

    em = sub.add_parser("eval-merge", help="join `ffan eval --num-shards` parts of a set")
    em.add_argument("dirs", nargs="+", help="OUT/SET-METHOD (its shard-*/ parts are joined)")
    em.add_argument("--goals-dir", default="datasets/goals")
    em.set_defaults(func=_cmd_eval_merge)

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
    pp.set_defaults(func=_cmd_paper)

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
    sw.add_argument(
        "--set",
        action="append",
        default=[],
        dest="sets",
        metavar="FIELD=V[,V...]",
        help="a ClothConfig override, e.g. --set solref=0.02,0.7 (repeatable)",
    )
    sw.add_argument(
        "--legacy",
        action="store_true",
        help="run the sweep with the simulator before issue 15's stability settings became the "
        "defaults (ffan_jax.sim.LEGACY_OVERRIDES); --set items override them",
    )
    sw.set_defaults(func=_cmd_sim_sweep)

    g = sub.add_parser("goals", help="evaluation goal sets: build them, or draw one")
    g.add_argument("action", choices=["build", "show"])
    g.add_argument("--dir", default="datasets/goals")
    g.add_argument("--grid", type=int, default=25)
    g.add_argument("--sets", default=None, help="build: comma-separated subset")
    g.add_argument("--set", default="aligned", help="show: which set")
    g.add_argument("--out", default="goals.png")
    g.set_defaults(func=_cmd_goals)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, TypeError, OSError, FloatingPointError) as e:
        if os.environ.get("FFAN_DEBUG"):  # the full traceback, for bug reports
            raise
        reason = " ".join(str(e).split()) or type(e).__name__
        print(f"ffan {args.command}: error: {reason}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ffan {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
