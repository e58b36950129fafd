"""Timing of one interaction evaluation, exact vs expanded (paper Fig. 2); used by the CLI and benchmarks/."""

from __future__ import annotations

import itertools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._features import KernelExpansion
from ._interaction import exact_interaction_value_and_grad, expanded_interaction
from ._kernels import Kernel


def _median_time(fn, args, repeats: int) -> tuple[float, float]:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times), first


def interaction_timing(
    kernel: Kernel,
    expansion: KernelExpansion,
    sizes: tuple[int, ...] = (100, 1_000, 10_000, 100_000),
    *,
    repeats: int = 3,
    exact_repeats_large: int = 1,
    block: int = 1024,
    seed: int = 0,
    progress=None,
) -> list[dict]:
    """Median time of one evaluation (value and gradient) of the exact and the expanded interaction.

    Positions are drawn from the benchmark start cloud N((0, -0.5, 0), 0.8 I). The exact evaluation at
    N >= 1e5 is repeated ``exact_repeats_large`` times only (it is O(N^2)). First-call times (compile
    included) are reported apart.
    """
    rng = np.random.default_rng(seed)
    exact_fn = jax.jit(lambda p: exact_interaction_value_and_grad(kernel, p, block=block))
    expanded_fn = jax.jit(jax.value_and_grad(lambda p: expanded_interaction(expansion, p)))
    rows = []
    for n in sizes:
        p = jnp.asarray(rng.normal(size=(n, kernel.dim)) * np.sqrt(0.8) + np.array([0.0, -0.5, 0.0])[: kernel.dim])
        reps = repeats if n < 100_000 else exact_repeats_large
        t_exact, first_exact = _median_time(exact_fn, (p,), reps)
        t_exp, first_exp = _median_time(expanded_fn, (p,), repeats)
        f_exact = float(exact_fn(p)[0])
        f_exp = float(expanded_fn(p)[0])
        row = {
            "N": n,
            "exact_s": t_exact,
            "expanded_s": t_exp,
            "ratio": t_exact / t_exp,
            "exact_first_call_s": first_exact,
            "expanded_first_call_s": first_exp,
            "F_exact": f_exact,
            "F_expanded": f_exp,
            "rel_error": abs(f_exp - f_exact) / abs(f_exact),
        }
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows


def growth_exponents(rows: list[dict], key: str) -> list[float]:
    """log(t2/t1) / log(N2/N1) between consecutive sizes (1 = linear, 2 = quadratic)."""
    out = []
    for a, b in itertools.pairwise(rows):
        out.append(float(np.log(b[key] / a[key]) / np.log(b["N"] / a["N"])))
    return out
