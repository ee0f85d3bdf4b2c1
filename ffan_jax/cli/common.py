"""What the `ffan` sub-commands share: the one-line usage errors, row printing, and the flags
several commands take."""

from __future__ import annotations

import argparse
import json

__all__ = [
    "FLOW_AVERAGES",
    "SEARCH_PLACES",
    "SEARCH_SCORES",
    "Parser",
    "add_alignment_args",
    "add_sim_args",
    "int_list",
    "print_row",
    "row_text",
    "sim_overrides",
]

# `PolicyConfig`'s choices, written out so that `ffan --help` imports no JAX (a test checks
# that they match `ffan_jax.policy`).
SEARCH_PLACES = ("centroid", "box", "edges", "outline")
SEARCH_SCORES = ("inliers", "shape", "chamfer", "shape-chamfer")
FLOW_AVERAGES = ("none", "half-turn", "mesh")


class Parser(argparse.ArgumentParser):
    """Usage errors in one line, like every other user error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def row_text(row: dict, as_json: bool, lists: bool = False) -> str:
    """One benchmark row: a JSON object, or key=value pairs (lists left out unless `lists`)."""
    if as_json:
        return json.dumps(row)
    return " ".join(
        f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in row.items()
        if lists or not isinstance(v, list)
    )


def print_row(row: dict, as_json: bool, lists: bool = False) -> None:
    print(row_text(row, as_json, lists), flush=True)


def int_list(text: str, flag: str) -> list[int]:
    """'1,2,3' -> [1, 2, 3]; positive integers only."""
    from ffan_jax.errors import InputError

    try:
        out = [int(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"{flag} wants comma-separated integers, got {text!r}") from None
    if not out or min(out) < 1:
        raise InputError(f"{flag} wants positive integers, got {text!r}")
    return out


def add_alignment_args(parser, what: str) -> None:
    """--first-pass, --search-place, --shape-rounds, --search-batch and --shape-grid (FFAN's
    estimated alignment), for `eval` and `bench policy`; None keeps the checkpoint's
    policy.json (or the PolicyConfig default)."""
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
    parser.add_argument(
        "--search-batch",
        type=int,
        default=None,
        help=what + "--first-pass search: candidates whose flow is computed at once; 0 = all "
        "(one vmap), 1 = one by one, faster on a CPU (default: the checkpoint's, or 0)",
    )
    parser.add_argument(
        "--shape-grid",
        type=int,
        default=None,
        help=what + "the shape rounds' kernel correlation read from the goal's kernel field "
        "on this many grid nodes a side; 0 = exact (default: the checkpoint's, or 0)",
    )


def add_sim_args(parser, what: str) -> None:
    """--set FIELD=V and --legacy: the simulator a command measures (`sim_overrides`)."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        dest="sets",
        metavar="FIELD=V[,V...]",
        help=f"a ClothConfig override for {what}, e.g. --set solref=0.02,0.7 (repeatable)",
    )
    parser.add_argument(
        "--legacy",
        action="store_true",
        help="the simulator before issue 15's stability settings became the defaults "
        "(ffan_jax.sim.LEGACY_OVERRIDES: no vertical drag, the cloth's own table contact, "
        "grasps that never slip, no sub-steps); --set items override them",
    )


def sim_overrides(args) -> dict:
    """`ClothConfig` overrides from --legacy and the --set items, which take precedence."""
    from ffan_jax.sim.cloth import LEGACY_OVERRIDES, config_overrides

    return {**(LEGACY_OVERRIDES if args.legacy else {}), **config_overrides(args.sets)}
