"""Where a reuse's fresh agents start: the problem's start controls against guesses from the solved agents.

Reads a run directory (its a, problem and solved agents), takes ``--fit-agents`` of its solved agents (a random
subset, the size of a typical estimate), and reuses the run's a on ``--agents`` fresh agents from each start, the
starts interleaved ``--repeats`` times in one process (float32, both CPU devices, the reuse's default solver and
rule):

- ``initial``: the problem's start controls (``mfcx reuse --start initial``);
- ``fitted``: the affine map fitted to the solved agents (``mfcx.FittedStart``, the default of ``mfcx reuse``);
- ``mean``: the solved agents' mean controls, the same for every agent;
- ``knnK``: the mean controls of the K solved agents with the nearest initial states.

Also reported: each guess's held-out relative error against the run's own controls of the agents not fitted to.

    python benchmarks/warm_start.py RUN [--fit-agents 100] [--agents 1000] [--starts initial,fitted,mean,knn5]
        [--repeats 2] [--max-passes P] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def guesses(x_fit: np.ndarray, th_fit: np.ndarray):
    """Start name -> function of (M, d) initial states giving (M, n, q) controls (None: the problem's start)."""
    import mfcx

    fitted = mfcx.FittedStart.fit(x_fit, th_fit)

    def knn(k: int):
        def guess(x):
            d2 = ((x[:, None, :] - x_fit[None]) ** 2).sum(-1)
            return th_fit[np.argsort(d2, axis=1)[:, :k]].mean(axis=1)

        return guess

    def start(name: str):
        if name == "initial":
            return None
        if name == "fitted":
            return fitted
        if name == "mean":
            return lambda x: np.broadcast_to(th_fit.mean(0), (len(x), *th_fit.shape[1:])).copy()
        if name.startswith("knn") and name[3:].isdigit():
            return knn(int(name[3:]))
        raise SystemExit(f"--starts: unknown start {name!r} (initial, fitted, mean, knnK)")

    return start


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--fit-agents", type=int, default=100)
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=12345, help="the fresh agents' seed")
    ap.add_argument("--starts", default="initial,fitted,mean,knn5")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--max-passes", type=int, help="cap each reuse (default: the run's solver.max_outer)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "warm-start.json"))
    args = ap.parse_args()
    import jax

    jax.config.update("jax_num_cpu_devices", 2)
    from mfcx._pipeline import load_run, solver_for
    from mfcx._run_files import load_solution

    cfg, problem, a, _ = load_run(args.run)
    if args.max_passes:
        cfg = replace(cfg, solver=replace(cfg.solver, max_outer=args.max_passes))
    solved, _ = load_solution(Path(args.run) / "solution.npz")
    x_all, th_all = solved["x0"], solved["theta"]
    pick = np.random.default_rng(0).permutation(len(x_all))
    fit, held = pick[: args.fit_agents], pick[args.fit_agents :]
    start = guesses(x_all[fit], th_all[fit])
    names = args.starts.split(",")
    held_out = {}
    for name in names:
        guess = start(name)
        if guess is not None and held.size:
            err = np.linalg.norm(guess(x_all[held]) - th_all[held], axis=(1, 2)) / np.linalg.norm(
                th_all[held], axis=(1, 2)
            )
            held_out[name] = {"median": float(np.median(err)), "p90": float(np.quantile(err, 0.9))}
    x0 = problem.initial.sample(args.agents, args.seed)
    solver = solver_for(cfg, reuse=True)
    rows = []
    for repeat in range(args.repeats):
        for name in names:
            guess = start(name)
            t0 = time.perf_counter()
            sol = solver.solve(problem, x0, a0=a, theta0=None if guess is None else guess(x0))
            wall = time.perf_counter() - t0
            last = sol.history[-1]
            rows.append(
                {
                    "start": name,
                    "repeat": repeat,
                    "passes": sol.outer_iterations,
                    "converged": bool(sol.converged),
                    "seconds_of_passes": wall - sol.compile_time_s,
                    "compile_s": sol.compile_time_s,
                    "objective_Jr": float(last["objective_Jr"]),
                    "unconverged_agents": int(last["unconverged_agents"]),
                    "worst_agent_grad_norm": float(last["worst_agent_grad_norm"]),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    result = {
        "machine": {"cpus": os.cpu_count(), "load_average_at_end": os.getloadavg()},
        "run": str(args.run),
        "problem": problem.name,
        "fit_agents": args.fit_agents,
        "agents": args.agents,
        "max_passes": cfg.solver.max_outer,
        "held_out_relative_error": held_out,
        "rows": rows,
        "median_seconds": {
            n: float(np.median([r["seconds_of_passes"] for r in rows if r["start"] == n])) for n in names
        },
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("held_out_relative_error", "median_seconds")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
