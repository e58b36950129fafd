"""What the descent loop's proximal term costs: one value and gradient of every agent's primal objective.

Rows, for N quadrotors of the preset (Nystrom features, 100 landmarks; float32; jitted, vmapped, one process):
  none               the objective without the term (the dual loops' evaluation)
  features' norm     ``(h/2) sum_k ||zeta_k(x) - zeta^0_k||^2_{K_r}``: all r features at every step
  kernel distance    ``(h/2) sum_k K(x, x) - 2 K(x, x^0) + K(x^0, x^0)`` (``solver.jacobi.metric = "kernel"``,
                     mfcx.KernelExpansion.proximity): one kernel value per step
The anchors are the agents' own at a perturbed control (computed once, as the solver does per primal step).
Each row: the median of --repeats timed calls after one warm-up, and its ratio to "none" in the same run.

    python benchmarks/proximal.py [--agents 50] [--repeats 30] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "proximal.json"))
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mfcx._agent import AgentProblem, rollout, step_anchors
    from mfcx._presets import build_problem, preset, with_agents

    problem = build_problem(with_agents(preset("quadrotor"), args.agents))
    x = jnp.asarray(problem.initial.sample(args.agents, 0), jnp.float32)
    rng = np.random.default_rng(0)
    theta = jnp.asarray(np.array([9.81, 0, 0, 0]) + 0.1 * rng.normal(size=(args.agents, problem.n, 4)), jnp.float32)
    a = jnp.asarray(0.01 * rng.normal(size=(problem.n, problem.r)), jnp.float32)
    start = theta + 0.05
    cases = {  # (the anchors, the kernel distance)
        "none": (None, False),
        "features' norm": (jax.vmap(lambda xi, t: step_anchors(problem, rollout(problem, xi, t)))(x, start), False),
        "kernel distance": (
            jax.vmap(lambda xi, t: step_anchors(problem, rollout(problem, xi, t), True))(x, start),
            True,
        ),
    }
    rows = {}

    def program(by_kernel):
        return jax.jit(
            jax.vmap(lambda xi, t, an: jax.value_and_grad(AgentProblem(problem, xi, a, an, 1.0, by_kernel))(t))
        )

    for name, (anchors, by_kernel) in cases.items():
        fn = program(by_kernel)
        call = lambda fn=fn, an=anchors: fn(x, theta, an)  # noqa: E731
        jax.block_until_ready(call())
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            times.append(time.perf_counter() - t0)
        rows[name] = {"median_ms": 1e3 * statistics.median(times)}
    for name, row in rows.items():
        row["ratio_to_none"] = row["median_ms"] / rows["none"]["median_ms"]
        print(f"{name:16s} {row['median_ms']:8.3f} ms  x{row['ratio_to_none']:.2f}")
    Path(args.out).write_text(json.dumps({"agents": args.agents, "r": problem.r, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
