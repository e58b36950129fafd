"""The same solve on every backend: the history must be the same to the last bit; the wall times are compared.

Runs a preset (default quadrotor, 1,000 agents, the paper's quad-1k) on ``LocalBackend(devices=1)``, on all
local devices (``LocalBackend()``, 2 CPU devices on a 2-core machine) and on ``InProcessShards(3)``, in ONE
process and in that order, and reports whether every record of the three histories (all but the wall time), the
controls and ``a`` are identical, with each backend's wall time (compile time apart) and the ratio of the
one-device time to the others. With ``--ray K`` also on :class:`mfcx.RayBackend` with K local workers (a local
Ray cluster; ``pip install 'mfcx[ray]'``), and the Ray overhead per outer iteration: the median time of an
iteration (from the history, compile and Ray start-up apart) against all local devices (issue 11: <= 5 % with
2 workers at quad-1k).

    python benchmarks/backends.py [--preset quadrotor] [--agents 1000] [--max-outer 200] [--ray 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quadrotor")
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--max-outer", type=int, default=200)
    ap.add_argument("--ray", type=int, default=0, metavar="K", help="also on K local Ray workers")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "backends.json"))
    args = ap.parse_args()
    from mfcx.cli import configure_jax

    configure_jax("float32")
    import numpy as np

    import mfcx
    from mfcx._presets import PRESETS, build_problem, build_solver, with_agents
    from mfcx._run_files import device_info

    cfg = with_agents(PRESETS[args.preset], args.agents)
    problem = build_problem(cfg)
    x0 = problem.initial.sample(cfg.problem.agents, cfg.problem.seed)
    base = replace(build_solver(cfg.solver), max_outer=args.max_outer)
    backends = {
        "local-1-device": mfcx.LocalBackend(devices=1),
        "local-all-devices": mfcx.LocalBackend(),
        "3-in-process-shards": mfcx.InProcessShards(shards=3),
    }
    if args.ray:
        backends[f"ray-{args.ray}-workers"] = mfcx.RayBackend(workers=args.ray)
    runs, sols = {}, {}
    for name, backend in backends.items():
        sol = replace(base, backend=backend).solve(problem, x0)
        sols[name] = sol
        runs[name] = {
            "outer_iterations": sol.outer_iterations,
            "converged": sol.converged,
            "objective_Jr": sol.final.get("objective_Jr"),
            "wall_time_s": sol.wall_time_s,
            "compile_time_s": sol.compile_time_s,
            "iteration_median_s": float(np.median(np.diff([0.0] + [h["wall_time_s"] for h in sol.history]))),
        }
        print(f"  {name}: {runs[name]}", file=sys.stderr, flush=True)

    def records(sol):
        return [{k: v for k, v in h.items() if k != "wall_time_s"} for h in sol.history]

    ref = sols["local-1-device"]
    same = {
        name: records(sol) == records(ref)
        and np.array_equal(sol.theta, ref.theta)
        and np.array_equal(sol.a, ref.a)
        and np.array_equal(sol.states, ref.states)
        for name, sol in sols.items()
    }
    one = runs["local-1-device"]["wall_time_s"]
    out = {
        "device": device_info(),
        "case": {"preset": args.preset, "agents": args.agents, "max_outer": args.max_outer},
        "runs": runs,
        "identical_to_one_device": same,
        "speedup_over_one_device": {name: one / r["wall_time_s"] for name, r in runs.items()},
    }
    if args.ray:
        local = runs["local-all-devices"]["iteration_median_s"]
        out["ray_overhead_per_iteration"] = runs[f"ray-{args.ray}-workers"]["iteration_median_s"] / local - 1.0
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float))
    keys = ("identical_to_one_device", "speedup_over_one_device", "ray_overhead_per_iteration")
    print(json.dumps({k: out[k] for k in keys if k in out}, indent=2))
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
