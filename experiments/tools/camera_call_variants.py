"""The camera policy's call time under setting variants, in one run (issue 17, docs/camera.md,
"A faster search"): `ffan_jax.eval.bench.bench_camera_policy` (one jitted call on the hard
set's scenes as 1,000-point clouds, the median of `--repeats`) for the bundle's settings and
each variant's overrides of them, each printed as a JSON line with its ratio to the first
variant's median (the reference, measured in the same run: this machine's speed drifts from
day to day).

Usage: python experiments/tools/camera_call_variants.py CKPT [VARIANT_JSON ...] [--repeats N]

Each VARIANT_JSON is an object of camera policy settings (`CAMERA_POLICY_FIELDS`), e.g.
'{"shape_grid": 128, "search_batch": 1}'; the bundle's settings ({}) come first when no
variant is {} already.
"""

import argparse
import json

from ffan_jax.eval.bench import bench_camera_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("variants", nargs="*", help="JSON objects of settings")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    variants = [json.loads(v) for v in args.variants]
    if not all(isinstance(v, dict) for v in variants):
        raise SystemExit("error: each variant must be a JSON object of settings")
    if {} not in variants:
        variants.insert(0, {})
    ref = None
    for v in variants:
        row = bench_camera_policy(ckpt=args.ckpt, repeats=args.repeats, overrides=v)
        ms = row["call_ms_median"]
        ref = ms if ref is None else ref
        out = {"overrides": v, "call_ms_median": round(ms, 1), "ratio_to_first": ms / ref}
        print(json.dumps({**out, "call_ms_all": row["call_ms_all"]}), flush=True)


if __name__ == "__main__":
    main()
