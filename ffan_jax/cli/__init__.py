"""The `ffan` command: argument parsing over library functions, one module per group of
sub-commands (`bench`, `data`, `train`, `evaluate`).

The project's own errors (`ffan_jax.errors.FfanError`: bad arguments, missing files, invalid
input) print one line and exit 2; any other exception is a bug and shows its traceback
(`FFAN_DEBUG=1` shows it for the project's errors too).
"""

from __future__ import annotations

import os
import sys

from ffan_jax.cli import bench, data, evaluate, train
from ffan_jax.cli.common import SEARCH_PLACES, SEARCH_SCORES, Parser, sim_overrides
from ffan_jax.errors import FfanError

__all__ = ["SEARCH_PLACES", "SEARCH_SCORES", "build_parser", "main", "sim_overrides"]


def build_parser() -> Parser:
    p = Parser(prog="ffan", description="FabricFlowAlignNet in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (bench, data, train, evaluate):
        group.add(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except FfanError as e:
        if os.environ.get("FFAN_DEBUG"):  # the full traceback, for bug reports
            raise
        reason = " ".join(str(e).split()) or type(e).__name__
        print(f"ffan {args.command}: error: {reason}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ffan {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0
