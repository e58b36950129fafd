"""Exact vs expanded interaction: one evaluation (value and gradient) for N = 1e2 .. 1e5 (paper Fig. 2).

Prints a table, writes JSON (default benchmarks/results/interaction.json) and checks that the expansion's
cost grows linearly in N (log-log slope between the two largest sizes below 1.3) and that the exact
evaluation at the largest N ran within the memory bound (peak resident memory of this process < 2 GiB).

    python benchmarks/interaction.py [--sizes 100,1000,10000,100000] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,1000,10000,100000")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "interaction.json"))
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", False)
    from mfcx._presets import PRESETS, build_problem
    from mfcx._run_files import device_info
    from mfcx._timing import growth_exponents, interaction_timing

    problem = build_problem(PRESETS["quadrotor"])
    sizes = tuple(int(float(s)) for s in args.sizes.split(","))
    rows = interaction_timing(
        problem.kernel,
        problem.expansion,
        sizes,
        progress=lambda r: print(
            f"  N={r['N']}: exact {r['exact_s']:.4g} s, expanded {r['expanded_s']:.4g} s", file=sys.stderr, flush=True
        ),
    )
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    exp_exact, exp_expanded = growth_exponents(rows, "exact_s"), growth_exponents(rows, "expanded_s")
    print(f"{'N':>8s} {'exact (s)':>11s} {'expanded (s)':>13s} {'exact/expanded':>15s} {'rel. error':>11s}")
    for r in rows:
        print(f"{r['N']:8d} {r['exact_s']:11.4g} {r['expanded_s']:13.4g} {r['ratio']:15.4g} {r['rel_error']:11.3g}")
    print(
        f"growth exponents (log-log slope between sizes): exact {[f'{e:.2f}' for e in exp_exact]}, expanded {[f'{e:.2f}' for e in exp_expanded]}"
    )
    print(f"peak resident memory of this process: {peak_gib:.2f} GiB")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "rows": rows,
                "exponents_exact": exp_exact,
                "exponents_expanded": exp_expanded,
                "peak_rss_gib": peak_gib,
                "device": device_info(),
            },
            indent=2,
        )
    )
    ok = True
    if len(rows) >= 2 and exp_expanded[-1] > 1.3:
        print(f"FAIL: the expansion's cost grows faster than linearly (slope {exp_expanded[-1]:.2f})")
        ok = False
    if peak_gib > 2.0:
        print(f"FAIL: peak memory {peak_gib:.2f} GiB exceeds 2 GiB")
        ok = False
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
