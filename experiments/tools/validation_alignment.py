"""The bundle's alignment choice rerun for chosen settings: `validation_alignment` (the
validation split's goals turned by +-180 deg, the same keys and data as `ffan bundle
--choose-alignment`) for the checkpoint's search with and without static-part shape rounds.

Usage: python experiments/tools/validation_alignment.py CKPT [--static 0.01]
    [--score chamfer|shape|shape-chamfer] [--static-both] [--rounds 2] [--guard]
    [--max-episode-step 0] [--flow-average bundle|none|half-turn|mesh]
    [--on val|procedural] [--samples 152]
(--on procedural: held-out procedural folds turned instead of the validation split, as
`ffan bundle --choose-alignment --alignment-on procedural` measures them; --samples: how many.)
(--flow-average: `PolicyConfig.flow_average` of both settings; default: the checkpoint's
policy.json's, as `ffan bundle --choose-alignment` measures them.)
(--static-both: both settings have the static-part shape rounds, so that --score is compared
with the bundle's own setting.)
(--guard: the second setting is the static-part shape rounds with `shape_guard`, ranked by
--score when given.)
(CKPT holds flownet/ and, when trained, align_flownet/; the data is the flownet's config's.)
"""

import argparse
import json
import os
import sys

from ffan_jax.checkpoints import bundled_policy
from ffan_jax.policy import FLOW_AVERAGES, SEARCH_SCORES
from ffan_jax.train.flow_eval import (
    ALIGNMENT_SOURCES,
    PROCEDURAL_ALIGNMENT_SAMPLES,
    validation_alignment,
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("--place", default="edges", help="search_place of both settings (edges)")
    ap.add_argument("--static", type=float, default=0.01, help="shape_static of the second (m)")
    ap.add_argument(
        "--score",
        choices=[s for s in SEARCH_SCORES if s != "inliers"],
        default=None,
        help="compare this search_score with the inliers (--static-both: both on the static part)",
    )
    ap.add_argument("--rounds", type=int, default=2, help="shape_rounds of the second setting (2)")
    ap.add_argument(
        "--guard",
        action="store_true",
        help="the second setting: static-part shape rounds with shape_guard (and --score)",
    )
    ap.add_argument(
        "--static-both",
        action="store_true",
        help="both settings with the static-part shape rounds (--static)",
    )
    ap.add_argument(
        "--max-episode-step", type=int, default=None, help="only samples up to this step (0: flat)"
    )
    ap.add_argument("--flow-average", choices=("bundle", *FLOW_AVERAGES), default="bundle")
    ap.add_argument("--on", choices=ALIGNMENT_SOURCES, default="val", help="whose goals are turned")
    ap.add_argument(
        "--samples",
        type=int,
        default=PROCEDURAL_ALIGNMENT_SAMPLES,
        help="--on procedural: how many folds",
    )
    args = ap.parse_args(argv)
    if not os.path.isdir(os.path.join(args.ckpt, "flownet")):
        print(f"error: {args.ckpt} has no flownet/", file=sys.stderr)
        return 1
    average = args.flow_average
    if average == "bundle":  # the bundle's policy.json, checked; "none" without one
        try:
            average = bundled_policy(args.ckpt).get("flow_average", "none")
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    if not args.static > 0.0:
        print(f"error: --static must be > 0, got {args.static}", file=sys.stderr)
        return 1
    base = {"first_pass": "search", "shape_rounds": 2, "search_place": args.place}
    if args.static_both:
        base["shape_static"] = args.static
    if args.guard:
        second = {**base, "shape_static": args.static, "shape_rounds": args.rounds}
        second.update(shape_guard=True, **({"search_score": args.score} if args.score else {}))
    elif args.score:
        second = {**base, "search_score": args.score, "shape_rounds": args.rounds}
    else:
        second = {**base, "shape_static": args.static, "shape_rounds": args.rounds}
    align_dir = os.path.join(args.ckpt, "align_flownet")
    rows = validation_alignment(
        os.path.join(args.ckpt, "flownet"),
        1,
        candidates=[base, second],
        align_dir=align_dir if os.path.isdir(align_dir) else None,
        max_episode_step=args.max_episode_step,
        flow_average=average,
        source=args.on,
        samples=args.samples,
    )
    for r in rows:
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
