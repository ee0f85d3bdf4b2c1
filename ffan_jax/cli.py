"""The `ffan` command: thin wrappers over library functions.

User errors (bad arguments, missing files, invalid input) print one line and exit 2; they never
show a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_bench(args) -> None:
    if args.what == "sim":
        from tqdm import tqdm

        from ffan_jax.sim.bench import bench_sim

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
    else:  # argparse restricts choices
        raise AssertionError(args.what)


def _cmd_render_fold(args) -> None:
    from ffan_jax.sim.cloth import ClothConfig
    from ffan_jax.sim.render import render_fold

    out = render_fold(args.out, fold=args.fold, cfg=ClothConfig(grid=args.grid))
    print(json.dumps(out))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ffan", description="FabricFlowAlignNet in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="benchmarks that print ratios against their references")
    b.add_argument("what", choices=["sim"])
    b.add_argument("--json", action="store_true", help="one JSON object per line")
    b.add_argument("--grids", default="25,47", help="comma-separated grid sizes")
    b.add_argument("--repeats", type=int, default=3, help="timed half folds per grid")
    b.add_argument("--workers", type=int, default=None, help="processes for folds/s (all cores)")
    b.add_argument("--self-collision", choices=["on", "off", "both"], default="on")
    b.add_argument("--no-reference", action="store_true", help="skip the reference config")
    b.set_defaults(func=_cmd_bench)

    r = sub.add_parser("render-fold", help="picture of a fold: before, mid-air, after")
    r.add_argument("--out", default="fold.png")
    r.add_argument("--fold", choices=["half", "diagonal"], default="half")
    r.add_argument("--grid", type=int, default=25)
    r.set_defaults(func=_cmd_render_fold)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError, PermissionError) as e:
        print(f"ffan {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ffan {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
