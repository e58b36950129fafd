"""Time to tolerance of the paper's solves (compile time apart), median/best of repeats, as a table + JSON.

The time to tolerance is the outer iterations' and the expansion's error target's (its checks along the solution
and its refits: `expansion_time_s`, neither iterations nor compilation, their programs' compilation in
`compile_time_s`); each run also records the iterations'
alone (`wall_time_s`, what the tables of releases before this one reported).

Cases: quad-1k, di-1k, quad-5k (primal-dual to tolerance; any quad-<N>, di-<N>, with k for thousands and an
optional seed as in quad-500s1), and coupled-vs-pd (quadrotor, time to ||grad J_r|| < 0.5 for primal-dual, coupled
with the expansion and coupled with the exact kernel, at N in --coupled-sizes). Targets on the 2-core CPU (issue
"second-order primal"): quad-1k <= 10 s, quad-5k <= 45 s.

    python benchmarks/solve.py [--cases quad-1k,di-1k,quad-5k,coupled-vs-pd] [--repeats 3] [--repeats-large 1]
        [--out FILE] [--max-outer K]   (a cap on the dual updates, e.g. to time di-1k's first K per update)
        [--primal lbfgs,ilqr]   (the primal-dual cases once per primal solver, in the same run: a ratio on
                                 the same machine; iLQR with its [solver.ilqr] defaults; the default, preset:
                                 each case's preset's own, L-BFGS for quad-N, iLQR for di-N)
        [--search backtracking,parallel]   (L-BFGS's line search: each primal-dual case with L-BFGS once per
                                 search, in the same run; the first is the default's)
        [--memory 20,10]         (L-BFGS's curvature pairs: likewise, once per value; the first is the default's)
        [--chunk 256,128]        (agents per block, solver.chunk: likewise, once per value, every primal solver)
        [--set KEY=VALUE ...]    (config overrides of every primal-dual case, as `mfcx solve --set`, after the
                                 variant's own settings; solver.precision=float64 runs the benchmark in float64)
With several variants of a case, its repeats are interleaved (variant 1, 2, ..., then again), so that a drift of
the machine's speed falls on all of them alike, and each variant's time is also given as the median of its
per-repeat ratios to the first variant's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import statistics
import sys
from dataclasses import replace
from pathlib import Path


def _preset_to_check():
    """The quadrotor preset, to check ``--set`` against before JAX is configured."""
    from mfcx._presets import PRESETS

    return PRESETS["quadrotor"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="quad-1k,di-1k,quad-5k,coupled-vs-pd")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of cheap cases (quad-1k, coupled-vs-pd)")
    ap.add_argument("--repeats-large", type=int, default=1, help="repeats of di-1k and quad-5k")
    ap.add_argument("--coupled-sizes", default="20,50,100,200,500,1000")
    ap.add_argument("--exact-max", type=int, default=1000, help="largest N for the exact coupled form")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "solve.json"))
    ap.add_argument(
        "--primal",
        default="preset",
        help="comma-separated primal solvers (config names) to run; preset: each case's preset's own (default)",
    )
    ap.add_argument("--search", default="backtracking", help="comma-separated L-BFGS line searches to run")
    ap.add_argument("--memory", default="", help="comma-separated L-BFGS memories to run (default: the preset's)")
    ap.add_argument("--chunk", default="", help="comma-separated solver.chunk values to run (default: the preset's)")
    ap.add_argument("--max-outer", type=int, default=0, help="cap on the dual updates (0: the preset's)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override of every primal-dual case"
    )
    args = ap.parse_args()
    from mfcx._config import apply_overrides
    from mfcx.cli import configure_jax

    try:  # checked once, and the precision read, before the first array
        precision = apply_overrides(_preset_to_check(), args.set).solver.precision
    except ValueError as exc:
        ap.error(str(exc))
    configure_jax(precision)
    from mfcx._pipeline import coupled_solve, solve_config
    from mfcx._presets import PRESETS, with_agents
    from mfcx._run_files import device_info

    results: dict = {"device": device_info(), "overrides": args.set, "cases": {}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save():
        out.write_text(json.dumps(results, indent=2, default=float))

    searches = args.search.split(",")
    memories = [int(m) for m in args.memory.split(",")] if args.memory else [None]
    chunks = [int(c) for c in args.chunk.split(",")] if args.chunk else [None]

    def pd_case(name, preset, n, seed, repeats):
        variants = []
        for named in args.primal.split(","):
            primal = PRESETS[preset].solver.primal_name() if named == "preset" else named
            for search in searches if primal == "lbfgs" else searches[:1]:
                for memory, chunk in itertools.product(memories if primal == "lbfgs" else memories[:1], chunks):
                    cfg = with_agents(PRESETS[preset], n, seed)
                    lbfgs = replace(cfg.solver.lbfgs, search=search)
                    if memory is not None:
                        lbfgs = replace(lbfgs, memory=memory)
                    solver = replace(cfg.solver, primal=primal, lbfgs=lbfgs)
                    if chunk is not None:
                        solver = replace(solver, chunk=chunk)
                    if args.max_outer:
                        solver = replace(solver, max_outer=args.max_outer)
                    cfg = apply_overrides(replace(cfg, solver=solver), args.set)
                    parts = [primal] if primal != "lbfgs" else []
                    parts += [search] if search != searches[0] else []
                    parts += [f"memory {memory}"] if memory is not None and memory != memories[0] else []
                    parts += [f"chunk {chunk}"] if chunk is not None and chunk != chunks[0] else []
                    variants.append((f"{name} ({', '.join(parts)})" if parts else name, cfg))
        runs: dict[str, list] = {label: [] for label, _ in variants}
        for _ in range(repeats):  # interleaved: a drift of the machine's speed falls on every variant alike
            for label, cfg in variants:
                runs[label].append(pd_run(label, cfg))
        first = runs[variants[0][0]]
        for label, _ in variants:
            rs = runs[label]
            results["cases"][label] = {
                "runs": rs,
                "median_time_s": statistics.median(r["time_s"] for r in rs),
                "best_time_s": min(r["time_s"] for r in rs),
                "median_wall_time_s": statistics.median(r["wall_time_s"] for r in rs),
                "best_wall_time_s": min(r["wall_time_s"] for r in rs),
                "median_expansion_time_s": statistics.median(r["expansion_time_s"] for r in rs),
                "median_ratio_to_first": statistics.median(
                    r["time_s"] / f["time_s"] for r, f in zip(rs, first, strict=True)
                ),
            }
        save()

    def pd_run(name, cfg):
        _, sol, summary = solve_config(cfg, exact=False)
        run = {
            "converged": sol.converged,
            "time_s": sol.time_to_tolerance_s,  # the iterations and the expansion's work, compilation apart
            "wall_time_s": sol.wall_time_s,
            "expansion_time_s": sol.expansion_time_s,
            "compile_time_s": sol.compile_time_s,
            "outer_iterations": len(sol.history),
            "primal": summary["primal_grad_norm"],
            "dual": summary["dual_residual"],
            "mfc": summary["mfc_grad_norm"],
            "objective_Jr": summary["objective_Jr"],
            "unconverged_agents": summary["unconverged_agents"],
        }
        print(f"  {name}: {run}", file=sys.stderr, flush=True)
        return run

    cases = args.cases.split(",")
    for case in cases:
        if case == "coupled-vs-pd":
            continue
        m = re.fullmatch(r"(quad|di)-(\d+)(k?)(?:s(\d+))?", case)
        if m is None:
            ap.error(f"--cases: {case!r} is not coupled-vs-pd, quad-<N> or di-<N> (N may end in k, then s<seed>)")
        n = int(m[2]) * (1000 if m[3] else 1)
        preset = "quadrotor" if m[1] == "quad" else "double-integrator"
        cheap = m[1] == "quad" and n <= 1000  # di-1k and quad-5k take minutes: --repeats-large
        pd_case(case, preset, n, None if m[4] is None else int(m[4]), args.repeats if cheap else args.repeats_large)
    if "coupled-vs-pd" in cases:
        rows = []
        for n in (int(s) for s in args.coupled_sizes.split(",")):
            cfg = with_agents(PRESETS["quadrotor"], n)
            row = {"N": n}
            for method in ("primal-dual", "coupled-expanded", "coupled-exact"):
                if method == "coupled-exact" and n > args.exact_max:
                    continue
                reps = args.repeats if n <= 50 else 1
                times, conv, parts = [], [], []
                for _ in range(reps):
                    if method == "primal-dual":
                        _, sol, _ = solve_config(replace(cfg), exact=False)
                    else:
                        _, sol, _ = coupled_solve(cfg, method.split("-")[1], max_iterations=20_000)
                    times.append(sol.time_to_tolerance_s)  # the coupled J_r form is checked too
                    parts.append({"wall_time_s": sol.wall_time_s, "expansion_time_s": sol.expansion_time_s})
                    conv.append(sol.converged)
                row[method] = {
                    "best_s": min(times),
                    "median_s": statistics.median(times),
                    "best_parts": parts[times.index(min(times))],  # the best repeat's iterations and expansion
                    "median_wall_time_s": statistics.median(p["wall_time_s"] for p in parts),
                    "converged": all(conv),
                    "repeats": reps,
                }
                print(f"  coupled-vs-pd N={n} {method}: {row[method]}", file=sys.stderr, flush=True)
            rows.append(row)
            results["cases"]["coupled-vs-pd"] = rows
            save()
    print(f"device: {results['device']}")
    for name, case in results["cases"].items():
        if name == "coupled-vs-pd":
            print(
                "\ncoupled-vs-pd (time to ||grad J_r|| < 0.5, best of repeats, seconds; compile time excluded, the "
                "expansion's checks and refits included)"
            )
            print(f"{'N':>6s} {'primal-dual':>12s} {'coupled J_r':>12s} {'coupled exact':>14s}")
            for row in case:

                def cell(m, row=row):
                    return (f"{row[m]['best_s']:.1f}" + ("" if row[m]["converged"] else "*")) if m in row else "-"

                print(
                    f"{row['N']:6d} {cell('primal-dual'):>12s} {cell('coupled-expanded'):>12s} {cell('coupled-exact'):>14s}"
                )
            print("(* = did not reach the tolerance)")
        else:
            r0 = case["runs"]
            print(
                f"{name}: median {case['median_time_s']:.1f} s, best {case['best_time_s']:.1f} s over {len(r0)} run(s) "
                f"(the iterations alone: median {case['median_wall_time_s']:.1f} s; the expansion's checks and refits: "
                f"median {case['median_expansion_time_s']:.1f} s); converged {[r['converged'] for r in r0]}; "
                f"outer iterations {[r['outer_iterations'] for r in r0]}; compile {r0[0]['compile_time_s']:.1f} s; "
                f"time / first variant's, median of the repeats: {case['median_ratio_to_first']:.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
