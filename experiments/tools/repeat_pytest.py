"""Run one pytest selection N times in a row and count the failures (issue 15, item 4: the
two-process training test, 20 runs with no failure).

    python experiments/tools/repeat_pytest.py 20 [--fresh-xla-cache] -- \
        -m slow tests/test_parallel.py -k two_processes

Prints one JSON line per run (its exit code, wall seconds and pytest's last line), then a
summary with the failures, the median and the longest wall time. A run that fails keeps its whole
output in `--keep DIR` (default logs/repeat_pytest), so a rare hang leaves both processes'
logs behind. `--fresh-xla-cache` gives every run an empty XLA compilation cache (tests/conftest.py
shares one cache across a test run's processes, so only the first run on a machine compiles
from scratch). Exits non-zero if any run failed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=int)
    ap.add_argument("--keep", default="logs/repeat_pytest")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    ap.add_argument("--fresh-xla-cache", action="store_true", help="an empty XLA cache per run")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = ap.parse_args(argv[:cut])
    args.pytest_args = argv[cut + 1 :]
    if args.runs < 1:
        raise SystemExit("runs must be at least 1")
    extra = args.pytest_args
    os.makedirs(args.keep, exist_ok=True)
    walls, failed = [], []
    for i in range(args.runs):
        env = dict(os.environ)
        cache = None
        if args.fresh_xla_cache:
            cache = tempfile.TemporaryDirectory(prefix="xla-cache-")
            env["JAX_COMPILATION_CACHE_DIR"] = cache.name
        t0 = time.perf_counter()
        try:
            p = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra],
                capture_output=True,
                text=True,
                timeout=args.timeout,
                env=env,
            )
            rc, out = p.returncode, p.stdout + p.stderr
        except subprocess.TimeoutExpired as e:
            rc = "timeout"
            out = (e.stdout or b"").decode() + (e.stderr or b"").decode()
        wall = time.perf_counter() - t0
        if cache is not None:
            cache.cleanup()
        walls.append(wall)
        last = out.strip().splitlines()[-1] if out.strip() else ""
        if rc != 0:
            failed.append(i)
            with open(os.path.join(args.keep, f"run{i:02d}.log"), "w") as f:
                f.write(out)
        print(json.dumps({"run": i, "rc": rc, "seconds": round(wall, 1), "last": last}), flush=True)
    print(
        json.dumps(
            {
                "runs": args.runs,
                "failed": len(failed),
                "failed_runs": failed,
                "median_seconds": round(statistics.median(walls), 1),
                "max_seconds": round(max(walls), 1),
                "fresh_xla_cache": args.fresh_xla_cache,
                "pytest_args": extra,
            }
        )
    )
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
