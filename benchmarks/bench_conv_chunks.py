"""XLA:CPU's 3x3 convolution on a whole batch against the same convolution one sample at a time
(why ``zebrajax.model.cpu_conv`` runs tensors above ``SPLIT_BYTES`` on batch chunks).

    python benchmarks/bench_conv_chunks.py 4 128 256     # the paper decoder's 128x128 layer
    python benchmarks/bench_conv_chunks.py 4 64 256

Arguments: batch, map side, channels (in = out).  Forward and input gradient (XLA's transposed
convolution), whole batch, split into single samples and, for the forward, split into 32-row
bands; 5 interleaved reps, medians, GFLOP/s.
"""

import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

NHWC = ("NHWC", "HWIO", "NHWC")


def conv(x, k):
    return lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=NHWC)


def main():
    n, h, c = (int(a) for a in sys.argv[1:4])
    rng = np.random.default_rng(0)
    k = jnp.asarray(rng.normal(size=(3, 3, c, c)) * 0.02, jnp.float32)
    x = jnp.asarray(rng.normal(size=(n, h, h, c)), jnp.float32)

    def per_sample(x, k):
        return jnp.concatenate([conv(x[i:i + 1], k) for i in range(n)], 0)

    def bands(x, k, r=32):
        xp = jnp.pad(x, ((0, 0), (1, 1), (0, 0), (0, 0)))
        return jnp.concatenate([lax.conv_general_dilated(
            xp[:, i:i + r + 2], k, (1, 1), ((0, 0), (1, 1)), dimension_numbers=NHWC)
            for i in range(0, h, r)], 1)

    def input_grad(f):
        aval = jax.ShapeDtypeStruct(x.shape, jnp.float32)
        return jax.jit(lambda g, k: jax.linear_transpose(lambda x: f(x, k), aval)(g)[0])

    fns = {"forward, whole batch": (jax.jit(conv), (x, k)),
           "forward, one sample at a time": (jax.jit(per_sample), (x, k)),
           "forward, 32-row bands": (jax.jit(bands), (x, k)),
           "input grad, whole batch": (input_grad(conv), (x, k)),
           "input grad, one sample at a time": (input_grad(per_sample), (x, k))}
    ref = fns["forward, whole batch"][0](x, k)
    for name in ("forward, one sample at a time", "forward, 32-row bands"):
        err = float(jnp.max(jnp.abs(fns[name][0](x, k) - ref)))
        assert err <= 1e-4 * float(jnp.max(jnp.abs(ref))), (name, err)
    for f, a in fns.values():
        jax.block_until_ready(f(*a))
    times = {name: [] for name in fns}
    for _ in range(5):
        for name, (f, a) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            times[name].append(time.perf_counter() - t0)
    gflop = 2 * n * h * h * c * c * 9 / 1e9
    print(f"{n}x{h}x{h}x{c} -> {c}, 3x3, {gflop:.1f} GFLOP, jax {jax.__version__}\n")
    print("| variant | ms | GFLOP/s |")
    print("|---|---|---|")
    for name, v in times.items():
        m = statistics.median(v)
        print(f"| {name} | {1e3 * m:.1f} | {gflop / m:.0f} |")


if __name__ == "__main__":
    main()
