"""Probe: the full 2-device FlowNet train step (the `ffan bench train` JAX worker, 625 nodes,
batch 8, 10 steps, one process per flag set) under XLA CPU flags. Single runs, not medians.

Usage: python experiments/tools/probes/xla_flags.py 25 2 base --xla_cpu_enable_fast_math=true ...
"""

import json
import os
import subprocess
import sys

side, dev = int(sys.argv[1]), int(sys.argv[2])
for fl in sys.argv[3:]:
    env = dict(os.environ, XLA_FLAGS="" if fl == "base" else fl)
    code = (
        "import json; from ffan_jax.train.bench import _jax_worker; "
        f"print('RESULT', json.dumps(_jax_worker({side}, 8, 64, 4, 10, 125, {dev})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT")]
    print(fl, json.loads(line[-1][7:])["samples_per_second"] if line else out.stderr[-400:])
