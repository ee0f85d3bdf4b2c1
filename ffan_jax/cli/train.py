"""`ffan train`, `ffan bundle`, `ffan flow-eval` and `ffan plot-train`: training runs."""

from __future__ import annotations

import json
import os

from ffan_jax.cli.common import FLOW_AVERAGES, SEARCH_PLACES, int_list


def _train(args) -> None:
    if args.host_devices > 1:  # before JAX's first computation: one CPU device per core
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={args.host_devices}"
        )
    import ffan_jax.baselines.ffn  # noqa: F401  (registers the FFN baseline's stages)
    from ffan_jax.config import apply_overrides, load_config
    from ffan_jax.train.experiment import train_experiment
    from ffan_jax.train.parallel import init_distributed

    if args.distributed or args.coordinator is not None:
        init_distributed(
            args.coordinator, args.num_processes, args.process_id, timeout_s=args.dist_timeout
        )
    out = train_experiment(
        apply_overrides(load_config(args.config), args.set),
        stage=args.stage,
        run_dir=args.run_dir,
        resume=args.resume,
        reuse=args.reuse,
        scale_batch=args.scale_batch,
    )
    print(json.dumps(out))


def _flow_eval(args) -> None:
    from ffan_jax.train.goal_eval import goal_set_flow_error

    rows = goal_set_flow_error(
        args.run_dir,
        int_list(args.k, "--k"),
        args.goals,
        ransac=not args.no_ransac,
        search=args.search,
        shape_rounds=args.shape_rounds,
        search_place=args.search_place,
        align_dir=args.align_flownet,
        flow_average=args.flow_average,
    )
    for row in rows:
        print(json.dumps(row), flush=True)


def _bundle(args) -> None:
    import ffan_jax.baselines.ffn  # noqa: F401  (registers the FFN baseline's stages)
    from ffan_jax.train.bundle import add_stages, bundle_run

    if args.stages:
        steps = add_stages(args.run_dir, args.out, args.stages.split(","))
        print(json.dumps({"out": args.out, "added": steps}))
        return
    ks = int_list(args.choose_k, "--choose-k") if args.choose_k else None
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


def _plot_train(args) -> None:
    import ffan_jax.baselines.ffn  # noqa: F401  (registers the FFN baseline's stages)
    from ffan_jax.train.plot import plot_train

    print(json.dumps({"plots": plot_train(args.run_dir, compare=args.compare, out=args.out)}))


def add(sub) -> None:
    t = sub.add_parser("train", help="train FlowNet and/or PickNet from an experiment config")
    t.add_argument("--config", default="default", help="experiments/NAME.py or a path")
    t.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config field, e.g. flownet.lr=3e-4 (repeatable; typed and checked)",
    )
    t.add_argument(
        "--stage",
        default="all",
        help="one stage (flownet, align_flownet, picknet, ffn_flownet, ffn_picknet), or all: "
        "every stage the config has, flow stages first",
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
    t.set_defaults(func=_train)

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
        choices=FLOW_AVERAGES,
        default="none",
        help="each pass's flow averaged over the mesh's symmetries (PolicyConfig.flow_average)",
    )
    fe.set_defaults(func=_flow_eval)

    bu = sub.add_parser(
        "bundle",
        help="copy a run's final checkpoints to a small bundle (RUN = --out: re-choose its "
        "policy.json only)",
    )
    bu.add_argument("run_dir", help="holds flownet/ and picknet/")
    bu.add_argument("--out", default="checkpoints/ffan")
    bu.add_argument(
        "--stages",
        default=None,
        metavar="STAGE,...",
        help="copy only these stages into the existing bundle --out, the rest of it kept "
        "(e.g. camera_flownet; RUN_STAGE=BUNDLE_STAGE bundles a run's stage under another "
        "stage's name, e.g. camera_final_flownet=camera_flownet; docs/camera.md)",
    )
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
        choices=FLOW_AVERAGES,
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
    bu.set_defaults(func=_bundle)

    pt = sub.add_parser("plot-train", help="draw a run's loss curves to PNG")
    pt.add_argument("run_dir", nargs="+", help="a run, or with --compare several stage dirs")
    pt.add_argument(
        "--compare",
        metavar="KEY",
        help="one plot of each stage dir's validation KEY (e.g. flow_error_mm); needs --out",
    )
    pt.add_argument("--out", help="--compare: the PNG to write")
    pt.set_defaults(func=_plot_train)
