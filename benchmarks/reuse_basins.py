"""Why reused trajectories differ more than a does (issue 12): a*_N and a*_ref reused with converged primal solves.

For one seed, as ``mfcx experiment reuse`` does it (the Nystrom prior, ``expansion.tol = 0``, so that every a is
on the same features): a*_N from a solve of N agents and a*_ref from REF agents (initial states of that seed), then
the same fresh test agents (seed 10,000 + seed) solved primal-only with each, to the reuse's per-agent rule, with
the primal solver of ``--primal`` (iLQR by default: it meets the rule where L-BFGS runs out of passes). Reported:
``||a_N - a_ref|| / ||a_ref||``, the trajectory difference ``||z(a_N) - z(a_ref)|| / ||z(a_ref)||`` over the test
agents, and how it is spread over the agents (each agent's own relative difference: median, 90th percentile,
max, and the share of the total squared difference carried by the 10 % most different agents). A difference
carried by a few agents is agents taking another local minimum of their own (non-convex) problem, not a small
change of every trajectory.

``--tols 0.5,0.05``: the reuses at each of these per-agent tolerances (``solver.tol``, within the preset's pass
budget), each compared as above, and the a*_ref reuses of each tolerance against the first's: how much of
the difference is the stopping rule rather than a.

    python benchmarks/reuse_basins.py [--seed 1] [--estimate 100] [--ref 1000] [--test-agents 1000]
        [--primal ilqr|lbfgs|switch] [--tols 0.5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--estimate", type=int, default=100)
    ap.add_argument("--ref", type=int, default=1000)
    ap.add_argument("--test-agents", type=int, default=1000)
    ap.add_argument("--primal", default="ilqr")
    ap.add_argument("--tols", default="0.5", help="comma-separated per-agent tolerances of the reuses")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "reuse-basins.json"))
    args = ap.parse_args()
    from mfcx.cli import configure_jax

    configure_jax("float32")
    import numpy as np

    from mfcx._pipeline import reuse, solve_config
    from mfcx._presets import PRESETS, with_agents

    tols = [float(t) for t in args.tols.split(",")]
    base = PRESETS["quadrotor"]
    base = replace(base, expansion=replace(base.expansion, tol=0.0))
    result: dict = {"seed": args.seed, "primal": args.primal, "test_agents": args.test_agents, "runs": {}}
    a_star, solved = {}, {}
    for n in (args.estimate, args.ref):
        problem, sol, _ = solve_config(with_agents(base, n, seed=args.seed), exact=False)
        result["runs"][f"estimate N={n}"] = {
            "converged": sol.converged,
            "outer_iterations": len(sol.history),
            "wall_time_s": sol.wall_time_s,
        }
        a_star[n] = np.asarray(sol.a)
        x0 = problem.initial.sample(args.test_agents, 10_000 + args.seed)
        for tol in tols:
            test = with_agents(base, args.test_agents, seed=10_000 + args.seed)
            test = replace(test, solver=replace(test.solver, primal=args.primal, tol=tol))
            again = reuse(problem, sol.a, x0, test)
            solved[n, tol] = np.asarray(again.states)
            name = f"reuse of a*_{n}" + ("" if len(tols) == 1 else f" at tol {tol:g}")
            result["runs"][name] = {
                "converged": again.converged,
                "passes": len(again.history),
                "wall_time_s": again.wall_time_s,
                "unconverged_agents": again.final.get("unconverged_agents"),
                "worst_agent_grad_norm": again.final.get("worst_agent_grad_norm"),
                "objective_Jr": again.final.get("objective_Jr"),
            }
            print(name, result["runs"][name], file=sys.stderr, flush=True)
    a_difference = float(np.linalg.norm(a_star[args.estimate] - a_star[args.ref]) / np.linalg.norm(a_star[args.ref]))
    compared = {
        t: _compare(solved[args.estimate, t], solved[args.ref, t]) | {"a_difference": a_difference} for t in tols
    }
    if len(tols) == 1:
        result |= compared[tols[0]]
    else:
        result["by_tol"] = {f"{t:g}": c for t, c in compared.items()}
        result[f"a*_ref reused at each tol against tol {tols[0]:g}"] = {
            f"{t:g}": _compare(solved[args.ref, t], solved[args.ref, tols[0]])["trajectory_difference"]
            for t in tols[1:]
        }
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


def _compare(z_n, z_ref) -> dict:
    """The trajectory difference of ``z_n`` from ``z_ref`` (agents, steps, d) and how it is spread over the agents."""
    import numpy as np

    per_agent = np.linalg.norm((z_n - z_ref).reshape(len(z_ref), -1), axis=1) / np.linalg.norm(
        z_ref.reshape(len(z_ref), -1), axis=1
    )
    sq = np.sort(np.sum((z_n - z_ref).reshape(len(z_ref), -1) ** 2, axis=1))[::-1]
    top = max(1, len(sq) // 10)
    return {
        "trajectory_difference": float(np.linalg.norm(z_n - z_ref) / np.linalg.norm(z_ref)),
        "per_agent": {
            "median": float(np.median(per_agent)),
            "p90": float(np.quantile(per_agent, 0.9)),
            "max": float(per_agent.max()),
            "top10_share_of_squared_difference": float(sq[:top].sum() / sq.sum()),
        },
    }


if __name__ == "__main__":
    sys.exit(main())
