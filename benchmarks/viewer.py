"""Responsiveness of `mfcx view` at 5,000 agents x 51 time steps in headless Chromium (software WebGL).

Builds a synthetic run directory of that size, writes the page, opens it and moves the time slider to
``--moves`` steps, timing each redraw in the page (performance.now() around Plotly.restyle and the frame it
draws). Prints the file size, build and load times and the median redraw, writes JSON (default
benchmarks/results/viewer.json), and exits non-zero when the median redraw exceeds ``--target-ms`` (1500 ms:
a user can scrub the slider) or the file exceeds 20 MB.

    python benchmarks/viewer.py [--agents 5000] [--steps 50] [--moves 9] [--target-ms 1500]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=5000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--moves", type=int, default=9)
    ap.add_argument("--target-ms", type=float, default=1500.0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "viewer.json"))
    args = ap.parse_args()
    from mfcx import viewer
    from test_viewer import open_page, redraw_to, start_browser, synthetic_run

    with tempfile.TemporaryDirectory() as tmp:
        run = synthetic_run(Path(tmp), N=args.agents, n=args.steps)
        t0 = time.perf_counter()
        page = viewer.write_viewer(run)
        build_s = time.perf_counter() - t0
        size_mb = page.stat().st_size / 1e6
        drv = start_browser()
        try:
            load_s = open_page(drv, page)
            steps = [round(k * args.steps / args.moves) for k in range(1, args.moves + 1)]
            times = [redraw_to(drv, k) for k in steps]
        finally:
            drv.quit()
    median = statistics.median(times)
    result = {
        "agents": args.agents,
        "time_points": args.steps + 1,
        "file_mb": round(size_mb, 2),
        "build_s": round(build_s, 2),
        "load_s": round(load_s, 2),
        "redraw_ms": [round(t, 1) for t in times],
        "redraw_median_ms": round(median, 1),
        "target_ms": args.target_ms,
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    ok = median <= args.target_ms and size_mb < 20
    print(
        f"median redraw {median:.0f} ms (target {args.target_ms:.0f} ms), file {size_mb:.1f} MB: {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
