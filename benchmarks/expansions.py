"""Kernel expansions compared on solved trajectories (issue 12): error against the exact kernel, cost, fit time.

For each run directory (a quad-1k and a di-1k solve: their ``solution.npz`` trajectories are the test set), every
expansion is measured by :func:`mfcx.kernel_relative_error` along those trajectories (per-step interaction error,
mean and worst step, over the run's agents; sampled same-step pairs), and timed: the fit (placing landmarks, or
nothing for the shipped network and random features) and the cost per evaluation, the priced field and its gradient
``a_k^T zeta_k(p)`` for 1,000 agents x n steps (the primal step's inner loop), median of 20, as a ratio to the
paper's network measured in the same process. Then the coupled J_r solve at 20 quadrotors with each expansion
against the coupled exact-kernel solve from the same start (exact J compared).

    python benchmarks/expansions.py --quad RUN_DIR --di RUN_DIR [--out FILE] [--no-coupled]
    python benchmarks/expansions.py --coupled-only [--out FILE]

The coupled rows solve J_r twice per expansion: with no refit (``expansion.tol = 0``) and with the default error
target (checked when L-BFGS converges, refitted on the swarm and solved on from there when missed).

Make the run directories with the default solver, e.g. ``mfcx solve quadrotor --no-plots --out runs/q1k`` and
``mfcx solve double-integrator --agents 1000 --set solver.max_outer=15 --no-plots --out runs/di1k`` (the double
integrator does not converge at 1,000 agents; its trajectories pass the obstacles after a few updates).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quad", help="run directory of a quadrotor solve (its trajectories)")
    ap.add_argument("--di", help="run directory of a double-integrator solve")
    ap.add_argument("--coupled-only", action="store_true", help="only the coupled 20-quadrotor comparison")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "expansions.json"))
    ap.add_argument("--no-coupled", action="store_true", help="skip the coupled 20-quadrotor comparison")
    ap.add_argument("--quad-network", help="also measure on this quadrotor run (e.g. a solve with the network)")
    ap.add_argument(
        "--rff-sizes",
        type=lambda text: [int(x) for x in text.split(",")],
        default=[100, 200],
        help="numbers of random Fourier features to measure, comma-separated (default 100,200)",
    )
    ap.add_argument("--rff-draws", type=int, default=1, help="random draws of each size (seeds 0, 1, ..)")
    ap.add_argument(
        "--fit-network",
        type=int,
        default=0,
        metavar="ITERATIONS",
        help="also fit the paper's network on each swarm's same-step pairs (the paper's schedule: 50000)",
    )
    args = ap.parse_args()
    if not args.coupled_only and (args.quad is None or args.di is None):
        ap.error("--quad and --di are required (or --coupled-only)")
    from mfcx.cli import configure_jax

    configure_jax("float32")
    import jax
    import jax.numpy as jnp
    import numpy as np

    import mfcx
    from mfcx._config import load_toml
    from mfcx._presets import PRESETS, build_problem, with_agents
    from mfcx._run_files import device_info, load_solution

    results: dict = {"device": device_info(), "runs": {}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save():
        out.write_text(json.dumps(results, indent=2, default=float))

    def cost_ms(expansion, n_steps, r):
        """Median ms of the priced field and its gradient for 1,000 agents x n steps (float32, jitted)."""
        rng = np.random.default_rng(0)
        xs = jnp.asarray(rng.normal(size=(1000, n_steps, 3)), jnp.float32)
        priced = expansion.priced(jnp.asarray(rng.normal(size=(n_steps, r)), jnp.float32))
        f = jax.jit(jax.vmap(jax.value_and_grad(lambda p: jnp.sum(priced.along(p)))))
        jax.block_until_ready(f(xs))
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            jax.block_until_ready(f(xs))
            times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)

    def timed(fn):
        """``(fn(), seconds it took)``."""
        t0 = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t0

    def variants(cfg, problem, states):
        """(name, problem with that expansion, fit seconds) for every expansion compared."""
        pos = states[:, 1:, :3]
        mean_path = pos.mean(axis=0)
        neural_cfg = replace(cfg, features=replace(cfg.features, type="neural"))
        net = build_problem(neural_cfg)
        yield "network (paper's, shipped), reference path", net, 0.0
        yield (
            "network, swarm's mean path",
            replace(net, expansion=mfcx.KernelExpansion(net.expansion.features, None, mean_path)),
            0.0,
        )
        for r in args.rff_sizes:
            for draw in range(args.rff_draws):  # draw 0: PRNGKey(0), the row of earlier runs
                rff = mfcx.RandomFourierFeatures.sample(jax.random.PRNGKey(draw), r, alpha=problem.kernel.alpha)
                name = f"random Fourier, r={r}" + (f", draw {draw}" if draw else "")
                yield name, replace(problem, expansion=mfcx.KernelExpansion(rff)), 0.0
        t0 = time.perf_counter()
        prior = build_problem(replace(cfg, features=replace(cfg.features, type="nystrom", file="", r=100)))
        yield "Nystrom prior r=100 (default before a solve), reference path", prior, time.perf_counter() - t0
        centred = (pos - mean_path).reshape(-1, 3)
        pick = np.random.default_rng(0).choice(centred.shape[0], min(20_000, centred.shape[0]), replace=False)
        hermite_cfg = replace(cfg, features=replace(cfg.features, type="hermite", file="", r=100))
        hermite, t_prior = timed(lambda: build_problem(hermite_cfg))
        families = (  # (prior's problem (refits stay in the family), fit on the centred swarm, shared / refit names)
            (
                problem,
                lambda: mfcx.fit_nystrom(problem.kernel, centred[pick], 100),
                "Nystrom r=100 on the swarm, mean path",
                "Nystrom r={} per step on the swarm (the refit)",
            ),
            (
                hermite,
                lambda: mfcx.fit_hermite(problem.kernel, centred, 100),
                "Hermite r=100, the swarm's measure, its mean path",
                "Hermite r={} per step, the swarm's measures (a refit)",
            ),
        )
        for prior, fit_shared, shared_name, refit_name in families:
            if prior is hermite:
                yield "Hermite prior r=100 (initial cloud's measure), reference path", hermite, t_prior
            shared, t_shared = timed(fit_shared)
            yield shared_name, replace(problem, expansion=mfcx.KernelExpansion(shared, None, mean_path)), t_shared
            for r in (50, 100, 150):
                refit, t_refit = timed(lambda r=r, prior=prior: mfcx.refit_expansion(prior, states, r))
                yield refit_name.format(r), refit, t_refit
        if args.fit_network:
            # the paper's network and loss, fitted on same-step pairs of this swarm about its mean path
            x, y = mfcx.swarm_pairs(pos, 100_000, centers=mean_path, local_sigma=problem.kernel.length_scale)
            fit = mfcx.FitConfig(
                lower=tuple(np.minimum(x.min(0), y.min(0))),
                upper=tuple(np.maximum(x.max(0), y.max(0))),
                iterations=args.fit_network,
                decay_every=max(1, args.fit_network // 5),
            )
            (net_fit, _), t_fit = timed(lambda: mfcx.fit_features(problem.kernel, fit, pairs=(x, y)))
            yield (
                f"network fitted on the swarm's pairs ({args.fit_network} iterations), its mean path",
                replace(problem, expansion=mfcx.KernelExpansion(net_fit, None, mean_path)),
                t_fit,
            )

    base_cost = None
    cases = [] if args.coupled_only else [("quad-1k", args.quad), ("di-1k", args.di)]
    if args.quad_network and not args.coupled_only:
        cases.append(("quad-1k, network's solution", args.quad_network))
    for label, run in cases:
        run = Path(run)
        # a run of an older release may not load its config.toml: the network's solution is the preset's problem
        cfg = PRESETS["quadrotor"] if label.startswith("quad-1k, network") else load_toml(run / "config.toml", PRESETS)
        arrays, _ = load_solution(run / "solution.npz")
        states = arrays["states"]
        problem = build_problem(cfg)
        rows = []
        for name, pb, fit_s in variants(cfg, problem, states):
            err = mfcx.kernel_relative_error(pb.kernel, pb.expansion, states[:, 1:, :3])
            ms = cost_ms(pb.expansion, pb.n, pb.r)
            if base_cost is None:
                base_cost = ms
            rows.append(
                {"expansion": name, "r": pb.r, **err, "fit_s": fit_s, "cost_ms": ms, "cost_ratio": ms / base_cost}
            )
            print(
                f"{label:10s} {name:62s} r={pb.r:4d} mean {err['interaction_rel_error_mean']:.4f} "
                f"max {err['interaction_rel_error_max']:.4f} pairs {err['pair_rel_error']:.4f} "
                f"fit {fit_s:5.2f}s cost {ms:6.1f} ms ({ms / base_cost:.2f}x)",
                flush=True,
            )
            results["runs"][label] = {"run": str(run), "agents": int(states.shape[0]), "rows": rows}
            save()

    if not args.no_coupled:
        from mfcx._coupled import exact_objective
        from mfcx._pipeline import coupled_solve

        cfg = with_agents(PRESETS["quadrotor"], 20)
        problem, exact_sol, _ = coupled_solve(cfg, "exact")
        x0 = exact_sol.x0
        j_exact = exact_objective(problem, x0, exact_sol.theta)
        coupled = {"exact_kernel_J": j_exact, "rows": []}
        for name, typ in (
            ("network (paper's)", "neural"),
            ("Nystrom prior r=100 (default)", "nystrom"),
            ("Hermite prior r=100", "hermite"),
        ):
            for target in ("no refit", "error target"):  # expansion.tol = 0, then the default target
                c = replace(cfg, features=replace(cfg.features, type=typ))
                if target == "no refit":
                    c = replace(c, expansion=replace(c.expansion, tol=0.0))
                pb, sol, report = coupled_solve(c, "expanded")
                j = exact_objective(pb, sol.x0, sol.theta)
                refits = report.get("expansion", {}).get("refinements", 0)
                coupled["rows"].append(
                    {
                        "expansion": name,
                        "target": target,
                        "refits": refits,
                        "iterations": sol.outer_iterations,
                        "wall_time_s": sol.wall_time_s,
                        "interaction_rel_error_max": (report.get("kernel_rel_error") or {}).get(
                            "interaction_rel_error_max"
                        ),
                        "exact_J": j,
                        "above_exact_kernel_optimum": j / j_exact - 1,
                    }
                )
                print(
                    f"coupled J_r, 20 quadrotors, {name}, {target} ({refits} refits, {sol.outer_iterations} "
                    f"iterations): exact J {j:.2f} vs {j_exact:.2f} ({100 * (j / j_exact - 1):+.2f} %)"
                )
        results["coupled_20"] = coupled
        save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
