"""Outer loops against each other on problems none of them was tuned on: updates and time to the three criteria.

Rows (issue 9's table): three linear-quadratic problems (8 double-integrator agents, linear features
zeta(x) = S x, SPD K_r, n = 10, 25, 50; float64, tol 1e-8, theta against the closed-form optimum), the quadrotor
at N = 20, 50, 100 (seed 3), 1,000 and 5,000 and the double integrator at N = 10 (presets, float32, the paper's
tol 0.5). Each row runs every loop of --loops from the same start in the same process (a ratio on the same
machine); the default loop is "fallback", the paper's is "proximal". A loop may name the stop rule's pairs after
a colon (``solver.finish``): "fallback:mean_field" also tests the controls with the prices K_r c of their own mean
features, "fallback" (= "fallback:iterate", the default) only the controls with the prices they answered (the
paper's). A loop may also name the L-BFGS iterations per update after an "@" ("newton@40": the dual Newton step with
40 iterations per update; the presets' 20 otherwise), and the fallback's first loop after a "/" ("fallback/newton@40":
the dual Newton step until it stalls, then the descent loop); a loop the row's primal solver cannot run (the dual Newton
step with iLQR, the double integrator's preset) is recorded as refused. Compile time is reported apart.

    python benchmarks/outer.py [--rows lq-10,lq-25,lq-50,quad-20,quad-50,quad-100,quad-1k,quad-5k,di-10]
        [--loops proximal,fallback,fallback:mean_field,newton,newton@40] [--max-outer 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

ROWS = "lq-10,lq-25,lq-50,quad-20,quad-50,quad-100,quad-1k,quad-5k,di-10"


def lq_problem(steps: int, seed: int):
    """8 double integrators, affine features zeta(x) = S x + b (r = 4) and K(x, y) = zeta(x)^T K_r zeta(y): the
    expansion is exact and J is a convex quadratic in the controls."""
    import jax.numpy as jnp
    import numpy as np

    import mfcx

    rng = np.random.default_rng(seed)
    S, b = jnp.asarray(rng.normal(size=(4, 3))), jnp.asarray(rng.normal(size=4))
    M = rng.normal(size=(4, 4))
    K_r = 30.0 * (M @ M.T / 4 + np.eye(4))

    def zeta(x):
        return S @ x + b

    return mfcx.Problem(
        dynamics=mfcx.DoubleIntegrator(),
        kernel=mfcx.CustomKernel(fn=lambda x, y: zeta(x) @ (jnp.asarray(K_r) @ zeta(y))),
        expansion=mfcx.KernelExpansion(mfcx.CustomFeatures(fn=zeta, n_features=4), K_r),
        terminal_cost=mfcx.QuadraticTerminal(alpha3=50.0, target=(0.0, 0.0, 2.0, 0.0, 0.0, 0.0)),
        initial=mfcx.GaussianInitial(np.zeros(6), 0.5),
        grid=mfcx.TimeGrid(T=1.0, n=steps),
        name=f"lq-{steps}",
    )


def lq_optimum(problem, x0):
    """The minimiser of the quadratic J: H theta = -g(0), by autodiff of the coupled objective (dense)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import mfcx

    shape = (x0.shape[0], problem.n, problem.dynamics.control_dim)
    f = lambda v: mfcx.coupled_objective(problem, jnp.asarray(x0), v.reshape(shape), "exact")  # noqa: E731
    zero = jnp.zeros(int(np.prod(shape)))
    H, g = jax.hessian(f)(zero), jax.grad(f)(zero)
    return np.asarray(jnp.linalg.solve(H, -g)).reshape(shape)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default=ROWS)
    ap.add_argument("--loops", default="proximal,fallback,fallback:mean_field")
    ap.add_argument("--max-outer", type=int, default=200)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "outer.json"))
    args = ap.parse_args()
    rows = args.rows.split(",")
    import jax

    jax.config.update("jax_num_cpu_devices", 2)
    import numpy as np

    import mfcx
    from mfcx._config import SolverConfig
    from mfcx._presets import PRESETS, build_problem, build_solver, with_agents
    from mfcx._run_files import device_info

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results: dict = {"device": device_info(), "rows": {}}
    if out.exists():  # rows measured earlier (another --rows) are kept
        results["rows"] = json.loads(out.read_text()).get("rows", {})

    for row in rows:
        kind, size = row.split("-")
        lq = kind == "lq"
        jax.config.update("jax_enable_x64", lq)
        if lq:
            problem = lq_problem(int(size), seed=int(size))
            x0 = np.asarray(problem.initial.sample(8, seed=1))
            truth = lq_optimum(problem, x0)
            base = SolverConfig(tol=1e-8, max_outer=args.max_outer, precision="float64")
        else:
            preset = {"quad": "quadrotor", "di": "double-integrator"}[kind]
            n_agents = 1000 if size == "1k" else 5000 if size == "5k" else int(size)
            seed = 3 if n_agents == 100 else 0
            cfg = with_agents(PRESETS[preset], n_agents, seed)
            problem = build_problem(cfg)
            x0 = np.asarray(problem.initial.sample(n_agents, seed))
            base = replace(cfg.solver, max_outer=args.max_outer)
        entry: dict = {}
        for name in args.loops.split(","):
            spec, _, iterations = name.partition("@")
            spec, _, finish = spec.partition(":")
            loop, _, first = spec.partition("/")
            settings = replace(base, outer=loop, finish=finish or base.finish)
            if first:  # "fallback/newton": the default loop starting with another loop than anderson
                settings = replace(settings, fallback=replace(settings.fallback, first=first))
            if iterations:
                settings = replace(settings, lbfgs=replace(settings.lbfgs, iterations=int(iterations)))
            solver = build_solver(settings)
            t = time.perf_counter()
            try:
                sol = solver.solve(problem, x0)
            except ValueError as err:  # a loop this row's primal solver cannot run
                entry[name] = {"refused": str(err)}
                print(row, name, "refused:", err, flush=True)
                continue
            total = time.perf_counter() - t
            final = sol.final
            res = {
                "converged": bool(sol.converged),
                "updates": sol.outer_iterations,
                "wall_time_s": sol.wall_time_s,
                "compile_time_s": sol.compile_time_s,
                "total_s": total,
                "objective_Jr": final.get("objective_Jr"),
                "criteria": {k: final.get(k) for k in ("primal_grad_norm", "dual_residual", "mfc_grad_norm")},
                "switched_at": next((r["iteration"] for r in sol.history if r.get("outer_stage") == 2), None),
                "mean_field_prices": bool(final.get("mean_field_prices")),
            }
            if lq:
                res["theta_relative_error"] = float(np.linalg.norm(sol.theta - truth) / np.linalg.norm(truth))
            elif problem.n * x0.shape[0] <= 50 * 1000:
                res["exact_J"] = mfcx.exact_objective(problem, x0, sol.theta)
            entry[name] = res
            print(row, name, json.dumps(res, default=float), flush=True)
        results["rows"][row] = entry
        out.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
