"""Probe: XLA CPU element-wise throughput on the 82 M attention scores of one 1,600-node step
(8 x 4 x 1600 x 1600 floats): streaming x * 2, jnp.exp, and exp as a polynomial. Medians of 5.

Usage: python experiments/tools/probes/xla_exp_floor.py
"""

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

LOG2E = 1.4426950408889634


def poly_exp(x):
    # exp(x) = 2^n 2^f, n = round(x log2 e), f in [-0.5, 0.5], 2^f by a degree-6 polynomial
    y = jnp.clip(x, -87.0, 88.0) * LOG2E
    n = jnp.round(y)
    f = y - n
    p = 1.5353362e-4
    for c in (1.3398874e-3, 9.6180249e-3, 5.5503406e-2, 2.4022650e-1, 6.9314718e-1, 1.0):
        p = p * f + c
    return p * jax.lax.bitcast_convert_type((n.astype(jnp.int32) + 127) << 23, jnp.float32)


def median_ms(f, x):
    jax.block_until_ready(f(x))
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


x = jnp.asarray(np.random.default_rng(0).standard_normal((32, 1600, 1600)) * 5 - 5, jnp.float32)
print(f"x * 2     {median_ms(jax.jit(lambda x: x * 2), x):.1f} ms")
print(f"jnp.exp   {median_ms(jax.jit(jnp.exp), x):.1f} ms")
print(f"poly exp  {median_ms(jax.jit(poly_exp), x):.1f} ms")
