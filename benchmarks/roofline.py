"""The roofline of one evaluation: FLOPs (XLA's own count) and time of each piece of quad-1k's per-agent work,
against this machine's matmul rate measured in the same run.

Pieces, for all N agents at once (vmap, jitted, float32 by default, one CPU device unless --devices):
  features fwd        zeta_k(p) for every agent and step (the preset's features: Nystrom, 100 landmarks shared by
                      the steps, the bulk of the FLOPs), by the solver's path (KernelExpansion.zeta_along)
  features fwd+bwd    the same with its vector-Jacobian product
  ... per-step        the same two after a refit (100 landmarks of their own per step, placed on the rollout)
  rollout             the scan over the n steps of the dynamics
  value+grad          one agent_cost value and gradient (what an L-BFGS iteration needs once, plus 5 values)
  lbfgs iteration     one L-BFGS iteration of the primal step (the default backtracking search: one value and
                      gradient at one trial point)
  ... parallel        the same with the parallel search (5 trial values at once, then a value and gradient)
  ilqr linearise      Jacobians of the dynamics and Hessians of every stage cost
  ilqr backward       the Riccati pass (one regularisation term)
  ilqr iteration      one whole iLQR iteration (ladder of 4 backward passes, 6 forward passes)
Each row: GFLOP (XLA cost analysis of the compiled program, every loop's body counted as often as it runs:
benchmarks/flops.py; XLA's own figure counts a loop's body once, and is reported beside it), median time of
--repeats, the GFLOP/s reached and that rate as a fraction of the measured matmul rate (a 1024 x 1024 float32
matmul, the best this machine does).

    python benchmarks/roofline.py [--agents 1000] [--repeats 5] [--precision float32] [--out FILE]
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
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "roofline.json"))
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.precision == "float64")
    import jax.numpy as jnp
    import numpy as np

    import flops  # this folder's loop-aware count (python benchmarks/roofline.py puts it on the path)
    import mfcx
    from mfcx._agent import positions, rollout
    from mfcx._presets import PRESETS, build_problem, with_agents
    from mfcx._run_files import device_info
    from mfcx.primal import _ilqr as il

    dtype = jnp.result_type(float)
    cfg = with_agents(PRESETS["quadrotor"], args.agents)
    problem = build_problem(cfg)
    n_agents, n = args.agents, problem.n
    x0 = jnp.asarray(problem.initial.sample(n_agents, 0), dtype)
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, problem.r)), dtype)
    theta = jnp.broadcast_to(jnp.asarray([9.81, 0.0, 0.0, 0.0], dtype), (n_agents, n, 4))
    states = jax.jit(jax.vmap(lambda x, th: rollout(problem, x, th)))(x0, theta)
    pos = positions(problem, states[:, 1:])
    # a random cotangent (with ones, XLA folds the backward pass's first product into a constant)
    cotangent = jnp.asarray(np.random.default_rng(1).normal(size=(n_agents, n, problem.r)), dtype)

    def agent(x):
        return mfcx.AgentProblem(problem, x, a)

    def zeta_all(p):
        return jax.vmap(problem.expansion.zeta_along)(p)  # the solver's path (mfcx._agent.step_features)

    def measure(name, fn, *xs):
        counted, compiled = flops.count(fn, *xs)
        jax.block_until_ready(compiled(*xs))
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(compiled(*xs))
            times.append(time.perf_counter() - t)
        return name, counted, statistics.median(times)

    # the machine's own matmul rate, in the same run
    m = jnp.ones((1024, 1024), dtype)
    _, _, mm_time = measure("matmul 1024", lambda u, w: u @ w, m, m)
    peak = 2 * 1024**3 / mm_time

    # the features after a refit: landmarks of their own per step, placed on these positions (mfcx._refine)
    from mfcx._refine import refit_expansion

    refitted = refit_expansion(problem, np.asarray(states), problem.r)

    def zeta_all_steps(p):
        return jax.vmap(refitted.expansion.zeta_along)(p)

    rows = [
        measure("features fwd", zeta_all, pos),
        measure("features fwd+bwd", lambda p, w: jax.vjp(zeta_all, p)[1](w), pos, cotangent),
        measure("features fwd, per-step landmarks", zeta_all_steps, pos),
        measure("  the same, fwd+bwd", lambda p, w: jax.vjp(zeta_all_steps, p)[1](w), pos, cotangent),
        measure("rollout", jax.vmap(lambda x, th: rollout(problem, x, th)), x0, theta),
        measure("value+grad", jax.vmap(lambda x, th: jax.value_and_grad(agent(x))(th)), x0, theta),
        measure("lbfgs iteration", jax.vmap(lambda x, th: mfcx.LBFGS(iterations=1).minimise(agent(x), th)), x0, theta),
        measure(
            "  the same, parallel search",
            jax.vmap(lambda x, th: mfcx.LBFGS(iterations=1, search="parallel").minimise(agent(x), th)),
            x0,
            theta,
        ),
        measure("ilqr linearise", jax.vmap(lambda x, z, th: il.linearise(agent(x), z, th)), x0, states, theta),
    ]
    model = jax.jit(jax.vmap(lambda x, z, th: il.linearise(agent(x), z, th)))(x0, states, theta)
    rows.append(measure("ilqr backward", jax.vmap(lambda mm: il.backward(mm, jnp.zeros((), dtype))), model))
    rows.append(
        measure("ilqr iteration", jax.vmap(lambda x, th: mfcx.ILQR(iterations=1).minimise(agent(x), th)), x0, theta)
    )
    out = {
        "device": device_info(),
        "agents": n_agents,
        "precision": args.precision,
        "matmul_gflops_per_s": peak / 1e9,
        "rows": [
            {
                "piece": name,
                "gflop": c.flops / 1e9,
                "xla_gflop_loops_once": c.xla_flops / 1e9,
                "while_loops": c.while_loops,
                "time_s": t,
                "gflops_per_s": c.flops / t / 1e9,
                "fraction_of_matmul": c.flops / t / peak,
            }
            for name, c, t in rows
        ],
    }
    print(f"matmul rate (1024 x 1024, {args.precision}): {peak / 1e9:.1f} GFLOP/s; {n_agents} agents, n = {n}")
    print(f"{'piece':<34} {'GFLOP':>9} {'(loops 1x)':>10} {'time s':>9} {'GFLOP/s':>9} {'of matmul':>10}")
    for r in out["rows"]:
        bound = " (a while loop counted once: a lower bound)" if r["while_loops"] else ""
        print(
            f"{r['piece']:<34} {r['gflop']:9.3f} {r['xla_gflop_loops_once']:10.3f} {r['time_s']:9.4f} "
            f"{r['gflops_per_s']:9.2f} {100 * r['fraction_of_matmul']:9.1f}%{bound}"
        )
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
