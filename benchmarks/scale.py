"""How a streamed reuse scales with the number of agents: wall time, time per agent, peak memory (issue 11).

Estimates a once (the quadrotor preset with ``--estimate-agents`` agents, the paper's reuse source), then runs
``mfcx reuse SRC --agents N --shard-agents S`` for each N of ``--sizes``, each in its own process (its peak
resident memory: the largest process of its tree, read by the parent from ``getrusage(RUSAGE_CHILDREN)`` of a
one-child wrapper). The whole process tree (with ``--backend ray``: the local cluster's workers, raylet and GCS,
all started under the command) is read from ``/proc`` every second: each process's own high-water mark (VmHWM)
and the sampled peak of the tree's summed resident memory (pages shared between processes, such as Ray's object
store, counted in each). Every size runs the same streamed code path, to the per-agent stopping rule (the reuse
default, quantile 0.99), in float32.

Reported per N: wall time of the reuse (the summary's sum over shards, compilation included, and the whole
command), passes, agents above tolerance, peak memory, time per agent; the log-log slope of the time against N
between consecutive sizes and over all of them; and what the largest measured time per agent predicts for 1e5
and 1e6 agents (issue 11's targets: 1e5 in <= 2 min and <= 4 GB, 1e6 in <= 20 min and <= 8 GB, slope <= 1.05).

    python benchmarks/scale.py [--sizes 1000,10000] [--estimate-agents 100] [--shard-agents 25000]
        [--backend local|ray] [--workers 2] [--set solver.primal=ilqr ...] [--start fitted,source,initial]
        [--checkpoint-seconds 60,0] [--runs N:S,...] [--out FILE]

``--start``: the fresh agents' first controls (``mfcx reuse --start``), one reuse per size and start, the starts
interleaved size by size so that their ratio is measured in the same run; the slopes and predictions are of the
first start given. ``--checkpoint-seconds``: likewise, one reuse per value (``mfcx reuse --checkpoint-seconds``:
how long a shard works before its checkpoint), crossed with the starts; two variants in all give their ratio.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

WRAPPER = (
    "import resource, subprocess, sys\n"
    "rc = subprocess.run(sys.argv[1:]).returncode\n"
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    "sys.exit(rc)\n"
)
TARGETS = {"1e5": {"seconds": 120, "gib": 4}, "1e6": {"seconds": 1200, "gib": 8}, "slope": 1.05}


def _descendants(root: int) -> list[int]:
    """``root`` and every process under it (from ``/proc/*/stat``'s parent ids)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):  # gone meanwhile
                continue
            children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def _memory_kib(pid: int) -> tuple[str, int, int] | None:
    """(its command's first 40 characters, VmRSS, VmHWM in KiB) of a live process, or None."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    kib = lambda key: int(fields.get(key, "0 kB").split()[0])  # noqa: E731
    return cmd[:40], kib("VmRSS"), kib("VmHWM")


class TreeMemory:
    """Polls a process tree every ``every`` seconds: each process's high-water mark, the summed RSS's peak."""

    def __init__(self, root: int, every: float = 1.0):
        self.root, self.every = root, every
        self.hwm: dict[int, tuple[str, int]] = {}
        self.sum_peak = 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.done.wait(self.every):
            total = 0
            for pid in _descendants(self.root)[1:]:  # not the wrapper itself
                got = _memory_kib(pid)
                if got:
                    cmd, rss, hwm = got
                    total += rss
                    self.hwm[pid] = (cmd, max(hwm, self.hwm.get(pid, ("", 0))[1]))
            self.sum_peak = max(self.sum_peak, total)

    def stop(self) -> dict:
        self.done.set()
        self.thread.join()
        gib = lambda kib: round(kib / 1024**2, 3)  # noqa: E731
        workers = [h for cmd, h in self.hwm.values() if cmd.startswith("ray::_Shard")]  # the shards' actors
        return {
            "tree_rss_sampled_peak_gib": gib(self.sum_peak),
            "shard_workers_hwm_gib": sorted((gib(h) for h in workers), reverse=True)[:8],
            "processes_hwm_gib": {
                f"{pid} {cmd}": gib(h) for pid, (cmd, h) in sorted(self.hwm.items(), key=lambda kv: -kv[1][1])[:6]
            },
        }


def _mfcx(*args: str) -> tuple[float, float, dict]:
    """``mfcx ARGS`` in a child process: (wall seconds, peak resident GiB of its largest process, its tree's
    memory as :class:`TreeMemory` read it)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", WRAPPER, sys.executable, "-m", "mfcx.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    tree = TreeMemory(proc.pid)
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    memory = tree.stop()
    if proc.returncode != 0:
        raise SystemExit(f"mfcx {' '.join(args)} failed ({proc.returncode}): {err.strip()[-2000:]}")
    return wall, int(out.strip().splitlines()[-1]) / 1024**2, memory  # ru_maxrss: KiB on Linux


def log_slopes(rows: list[dict]) -> tuple[list[float], float | None]:
    """The log-log slopes of the reuse time against N between consecutive rows, and from the first to the last."""

    def slope(a: dict, b: dict) -> float:
        return math.log(b["reuse_s"] / a["reuse_s"]) / math.log(b["agents"] / a["agents"])

    return [slope(a, b) for a, b in itertools.pairwise(rows)], (slope(rows[0], rows[-1]) if len(rows) > 1 else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--estimate-agents", type=int, default=100)
    ap.add_argument("--shard-agents", type=int, default=25_000)
    ap.add_argument("--backend", choices=("local", "ray"), default="local")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--max-passes",
        type=int,
        help="cap each shard's reuse at this many passes (time per agent-pass; default: the source's 200)",
    )
    ap.add_argument("--runs", default="", help="extra N:S pairs run after --sizes, e.g. 16000:4000 (memory by shard)")
    ap.add_argument("--keep", help="keep the runs in this folder (default: a temporary one, removed)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a solver.* key for the reuses (repeatable)"
    )
    ap.add_argument("--start", default="fitted", help="comma-separated: fitted (the default), source, initial")
    ap.add_argument(
        "--checkpoint-seconds",
        default="",
        help="comma-separated `mfcx reuse --checkpoint-seconds` values, each a variant (default: the command's)",
    )
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "scale.json"))
    args = ap.parse_args()
    starts = args.start.split(",")
    if not starts or any(x not in ("fitted", "source", "initial") for x in starts):
        ap.error(f"--start: expected fitted, source or initial, got {args.start!r}")
    waits = [float(x) for x in args.checkpoint_seconds.split(",") if x] or [None]
    variants = list(itertools.product(starts, waits))  # (start, checkpoint seconds), interleaved size by size
    sizes = [int(float(x)) for x in args.sizes.split(",")]
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mfcx-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    src = work / f"estimate-{args.estimate_agents}"
    t_est = 0.0
    if not (src / "summary.json").is_file():
        t_est, _, _ = _mfcx(
            "solve", "quadrotor", "--agents", str(args.estimate_agents), "--seed", "1", "--no-plots", "--no-exact",
            "--quiet", "--force", "--out", str(src),
        )  # fmt: skip
    est = json.loads((src / "summary.json").read_text())
    if args.max_passes:  # the same a and problem, the reuse's budget capped (the fingerprint is the problem's)
        import shutil
        from dataclasses import replace

        from mfcx._config import load_toml
        from mfcx._presets import PRESETS

        capped = work / f"estimate-{args.estimate_agents}-cap{args.max_passes}"
        shutil.copytree(src, capped, dirs_exist_ok=True)
        cfg = load_toml(src / "config.toml", PRESETS)
        cfg = replace(cfg, solver=replace(cfg.solver, max_outer=args.max_passes))
        (capped / "config.toml").write_text(cfg.to_toml())
        src = capped
    backend = ["--backend", "ray", "--workers", str(args.workers)] if args.backend == "ray" else []
    rows = []
    runs = [(n, args.shard_agents) for n in sizes]
    runs += [tuple(int(float(x)) for x in pair.split(":")) for pair in args.runs.split(",") if pair]
    for (n, shard), (start, wait) in itertools.product(runs, variants):
        out = work / f"reuse-{n}-{shard}-{start}-{wait}"
        wall, gib, tree = _mfcx(
            "reuse", str(src), "--agents", str(n), "--seed", "2", "--shard-agents", str(shard),
            "--no-plots", "--quiet", "--force", "--out", str(out), "--start", start, *backend,
            *(x for item in args.set for x in ("--set", item)),
            *(("--checkpoint-seconds", str(wait)) if wait is not None else ()),
        )  # fmt: skip
        s = json.loads((out / "summary.json").read_text())
        st = s["streamed"]
        rows.append(
            {
                "agents": n,
                "start": start,
                "checkpoint_seconds": wait,
                "shard_agents": shard,
                "shards": st["shards"],
                "reuse_s": st["wall_time_s"],
                "compile_s": st["compile_time_s"],
                "command_s": wall,
                "peak_gib": gib,
                "memory": tree,
                "passes_max": st["passes_max"],
                "passes_mean": st["passes_mean"],
                "converged": s["converged"],
                "unconverged_agents": st["unconverged_agents"],
                "worst_agent_grad_norm": st["worst_agent_grad_norm"],
                "objective_Jr": s["objective_Jr"],
                "us_per_agent": 1e6 * st["wall_time_s"] / n,
                "us_per_agent_pass": 1e6 * st["wall_time_s"] / (n * st["passes_mean"]),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    first = rows[:: len(variants)][: len(sizes)]  # one shard size and the first variant: time against N
    slopes, overall = log_slopes(first)
    per_agent = first[-1]["reuse_s"] / first[-1]["agents"]
    label = lambda start, wait: start if len(waits) == 1 else f"{start}_wait{wait:g}"  # noqa: E731
    ratios = (
        [
            {
                "agents": r["agents"],
                "shard_agents": r["shard_agents"],
                f"{label(*variants[1])}_over_{label(*variants[0])}": o["reuse_s"] / r["reuse_s"],
            }
            for r, o in zip(rows[:: len(variants)], rows[1 :: len(variants)], strict=True)
        ]
        if len(variants) == 2
        else []
    )
    predicted = {f"1e{k}": per_agent * 10**k for k in (5, 6)}
    result = {
        "machine": {"cpus": os.cpu_count(), "load_average_at_end": os.getloadavg()},
        "backend": args.backend + (f" ({args.workers} workers)" if backend else ""),
        "reuse_settings": args.set,
        "estimate": {"agents": args.estimate_agents, "seconds": t_est, "converged": est.get("converged")},
        "shard_agents": args.shard_agents,
        "max_passes": args.max_passes,
        "rows": rows,
        "starts": starts,
        "checkpoint_seconds": waits,
        "time_ratios": ratios,
        "slopes": slopes,
        "slope_overall": overall,
        "predicted_seconds_from_largest": predicted,
        "targets": TARGETS,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(
        json.dumps({k: result[k] for k in ("time_ratios", "slopes", "slope_overall", "predicted_seconds_from_largest")})
    )
    if not args.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
