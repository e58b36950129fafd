"""The paper's experiments as importable ``run_*(out, ...)`` functions (PROBLEMS.md, "benchmark cases").

Each writes its metrics as JSON and its figures (PNG, and SVG for the paper's figures) into ``out`` and returns
the metrics; a solve case writes its run directory and every figure of :func:`mfcx.report.write_figures` into
``out/figures/``. ``quick=True`` runs a toy size of the same code path (the smoke tests use it).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from . import _io
from . import _run_files as rd
from ._config import PRIMALS, RunConfig, apply_overrides
from ._fit import FitConfig, fit_features
from ._kernels import GaussianKernel, InverseMultiquadricKernel
from ._pipeline import (
    coupled_solve,
    curvature_preconditioner,
    precondition_label,
    reuse,
    solve_config,
    solve_in_dir,
    wants_preconditioner,
)
from ._presets import PRESETS, build_problem, build_solver, with_agents
from ._progress import describe_record
from ._timing import growth_exponents, interaction_timing
from ._warm import FittedStart
from .primal._precondition import DEFAULT_SAMPLE

EXPERIMENTS = ("di-1k", "quad-1k", "quad-5k", "coupled-vs-pd", "reuse", "interaction-timing", "kernel-fit")


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


QUICK_STEPS = 10  # --quick: time steps (the presets have 50)
INNER_ITERATIONS = ("iterations", "gd_iterations")  # a primal table's iterations per dual update (--quick: <= 5)


def _quick(cfg: RunConfig, agents: int, outer: int = 3) -> RunConfig:
    """A toy size of the same code path: few agents, ``QUICK_STEPS`` steps, a few outer and inner iterations
    (every primal solver's table capped: the one the preset names, and those a switch runs)."""
    s = cfg.solver
    budgets = {}
    for name in PRIMALS:
        table = getattr(s, name)
        caps = {f.name: min(getattr(table, f.name), 5) for f in fields(table) if f.name in INNER_ITERATIONS}
        if caps:
            budgets[name] = replace(table, **caps)
    return with_agents(
        replace(
            cfg,
            problem=replace(cfg.problem, n=min(cfg.problem.n, QUICK_STEPS)),
            solver=replace(s, max_outer=outer, **budgets),
        ),
        agents,
    )


def _solve_figures(path: Path, quiet: bool) -> list[Path]:
    """Every figure of a solved run directory, in ``path / "figures"`` (``mfcx.report.write_figures``)."""
    from .report import write_figures

    return write_figures(path, quiet=quiet)


def run_solve_case(
    name: str, preset_name: str, agents: int, out: Path, *, quick: bool, force: bool, quiet: bool, plots: bool
) -> dict:
    cfg = with_agents(PRESETS[preset_name], agents)
    if quick:
        cfg = _quick(cfg, min(agents, 16))
    _log(quiet, f"{name}: {cfg.name}, N = {cfg.problem.agents}")
    # a checkpointed run directory like `mfcx solve`'s: a killed quad-5k continues with `mfcx solve --resume OUT`
    _, _, summary = solve_in_dir(
        cfg,
        out,
        force=force,
        progress=None if quiet else (lambda rec: _log(False, "  " + describe_record(rec))),
        command=["mfcx", "experiment", name],
    )
    path = out
    _io.write_json(path / "metrics.json", _clean(summary))
    if plots:
        _solve_figures(path, quiet)
    return summary


def run_kernel_fit(
    out: Path,
    *,
    kernel: str = "gaussian",
    sigma: float = 1.0,
    c: float = 1.0,
    beta: float = 0.5,
    lower=None,
    upper=None,
    iterations: int = 50_000,
    seed: int = 0,
    force: bool = False,
    quiet: bool = True,
    plots: bool = True,
    progress: Callable[[int, float], None] | None = None,
) -> dict:
    """Fit neural features, write ``features.npz`` + ``report.json`` (+ ``kernel.png``) into ``out``.

    ``progress(iteration, loss)`` is called every report interval (default: a plain line unless ``quiet``).
    """
    k = GaussianKernel(sigma=sigma) if kernel == "gaussian" else InverseMultiquadricKernel(c=c, beta=beta)
    base = FitConfig()
    # the paper's schedule decays 5 times over 5e4 iterations: a shorter fit keeps the same shape
    decay_every = base.decay_every if iterations >= 5 * base.decay_every else max(1, iterations // 5)
    cfg = replace(
        base,
        lower=lower or base.lower,
        upper=upper or base.upper,
        iterations=iterations,
        decay_every=decay_every,
        seed=seed,
    )
    every = max(1, min(1000, iterations))
    cfg = replace(cfg, iterations=-(-iterations // every) * every)
    with rd.RunWriter(out, force) as w:
        t0 = time.perf_counter()
        net, report = fit_features(
            k,
            cfg,
            report_every=every,
            progress=progress
            if progress is not None or quiet
            else (
                lambda i, loss: print(
                    f"  fit iteration {i:6d}  loss {loss:.4e}  {time.perf_counter() - t0:6.1f} s",
                    file=sys.stderr,
                    flush=True,
                )
            ),
        )
        rep = report.to_dict() | {"kernel": k.describe()}
        net.save(w.path("features.npz"), report=rep)
        w.json("report.json", _clean(rep))
        if plots:
            from . import plots as pl
            from ._features import KernelExpansion

            pl.save(pl.kernel_slice(k, KernelExpansion(net), cfg.lower, cfg.upper), w.path("kernel.png"))
        w.commit()
    return rep


def run_interaction_timing(
    out: Path, *, sizes=(100, 1_000, 10_000, 100_000), force: bool = False, plots: bool = True, quiet: bool = True
) -> list[dict]:
    cfg = PRESETS["quadrotor"]
    problem = build_problem(cfg)
    with rd.RunWriter(out, force) as w:
        rows = interaction_timing(
            problem.kernel, problem.expansion, tuple(sizes), progress=None if quiet else (lambda r: _log(False, str(r)))
        )
        w.json(
            "timing.json",
            {
                "rows": rows,
                "exponents_exact": growth_exponents(rows, "exact_s"),
                "exponents_expanded": growth_exponents(rows, "expanded_s"),
                "device": rd.device_info(),
            },
        )
        if plots:
            from . import plots as pl

            pl.save_all(pl.timing(rows, title="interaction, one evaluation"), w.tmp, "timing")
        w.commit()
    return rows


def run_coupled_vs_pd(
    out: Path, *, quick: bool, force: bool, quiet: bool, plots: bool, sizes=(20, 50), repeats: int = 3
) -> dict:
    """Time to ||grad J_r|| < tol: primal-dual vs coupled (expansion and exact), best of ``repeats``."""
    if quick:
        sizes, repeats = (6,), 1
    results: dict = {"sizes": list(sizes), "cases": []}
    with rd.RunWriter(out, force) as w:
        for n in sizes:
            cfg = with_agents(PRESETS["quadrotor"], n)
            if quick:
                cfg = _quick(cfg, n, outer=5)
            row: dict = {"N": n}
            curves = {}
            for method in ("primal-dual", "coupled-expanded", "coupled-exact"):
                best = None
                for _ in range(repeats):
                    if method == "primal-dual":
                        _, sol, _ = solve_config(cfg, exact=False)
                    else:
                        _, sol, _ = coupled_solve(cfg, method.split("-")[1], max_iterations=20 if quick else 20_000)
                    if best is None or sol.time_to_tolerance_s < best.time_to_tolerance_s:
                        best = sol
                row[method] = {
                    "converged": best.converged,
                    "time_s": best.time_to_tolerance_s,
                    "wall_time_s": best.wall_time_s,
                    "expansion_time_s": best.expansion_time_s,
                    "compile_time_s": best.compile_time_s,
                    "iterations": len(best.history),
                }
                curves[method] = best.history
                _log(quiet, f"coupled-vs-pd N={n} {method}: {row[method]}")
            results["cases"].append(row)
            w.json(f"history-N{n}.json", _clean(curves))
            if plots:
                from . import plots as pl

                pl.save_all(
                    pl.gradient_vs_time(curves, cfg.solver.tol, title=f"quadrotor, N = {n}: coupled vs primal-dual"),
                    w.tmp,
                    f"gradnorm-N{n}",
                )
        w.json("metrics.json", _clean(results))
        w.commit()
    return results


def run_reuse(
    out: Path,
    *,
    quick: bool,
    force: bool,
    quiet: bool,
    plots: bool,
    sizes=(100, 400, 800, 1000),
    test_agents: int = 1000,
    seeds=(1, 2, 3, 4),
    reuse_overrides: tuple[str, ...] = (),
    reuse_start: str = "fitted",
) -> dict:
    """Estimate a with N agents, re-solve the primal for the same fresh agents with each a (paper Fig. 6, 8).

    For every seed: a*_N from a solve of N agents (initial states of that seed), for each N in ``sizes``; then
    ``test_agents`` fresh agents (their own seed) solved primal-only with each a*_N, to the reuse's default rule
    (every agent's own gradient norm <= tol) and to the paper's averaged criterion. Reported per seed and as mean
    and spread over the seeds: ``||z(a*_N) - z(a*_ref)|| / ||z(a*_ref)||`` (the fresh agents' trajectories) under
    both rules and ``||a*_N - a*_ref|| / ||a*_ref||``, ref the largest N; and, for a*_ref, the difference between
    its two reuses (what stopping at the averaged criterion leaves in the trajectories). All estimates share the
    config's features (the Nystrom prior; ``expansion.tol = 0``): a's of different feature maps could not be
    compared entry by entry. ``reuse_overrides`` (``--reuse-set``: ``solver.*`` and ``backend.*`` items, as for
    ``mfcx reuse --set``) change the reuses' settings alone, e.g. ``solver.primal="ilqr"``. ``reuse_start``: where
    the fresh agents start, ``"fitted"`` (the default of ``mfcx reuse``: the affine map fitted to the estimate's own
    solved agents, :class:`mfcx.FittedStart`, so each reuse starts from what its own estimate learnt) or
    ``"initial"`` (the problem's start controls, the same for every estimate). As ``mfcx reuse`` does, each reuse's
    L-BFGS is preconditioned by the mean curvature of its own estimate's first solved agents at its a
    (``solver.precondition = "auto"``, :func:`mfcx.mean_curvature`; ``--reuse-set solver.precondition='"none"'``
    runs the reuses without).

    Finished work is kept in ``.NAME.cache`` beside ``out`` (each estimate's a and summary, each seed's result,
    checked against the problem and solver settings): a run killed or interrupted goes on from there when run
    again; the cache is removed once ``out`` is written.
    """
    if reuse_start not in ("fitted", "initial"):
        raise ValueError(f"reuse_start: expected 'fitted' or 'initial', got {reuse_start!r}")
    base = PRESETS["quadrotor"]
    if quick:
        sizes, test_agents, seeds = (6, 10), 10, seeds[:1]
    base = replace(base, expansion=replace(base.expansion, tol=0.0))
    apply_overrides(base, list(reuse_overrides))  # a bad item is refused here, before anything is solved or written
    ref_n = sizes[-1]
    cache = _Cache(out.parent / f".{out.name}.cache")
    per_seed, a_store, trajs = [], {}, {}
    with rd.RunWriter(out, force) as w:
        for seed in seeds:
            test_seed = 10_000 + seed
            test_cfg = with_agents(base if not quick else _quick(base, test_agents), test_agents, seed=test_seed)
            test_cfg = apply_overrides(test_cfg, list(reuse_overrides))
            averaged_cfg = replace(test_cfg, solver=replace(test_cfg.solver, stop="averaged"))
            problem = build_problem(test_cfg)
            a_star, estimates, starts, samples = {}, {}, {}, {}
            dims = (problem.n, problem.r, problem.dynamics.state_dim, problem.dynamics.control_dim)
            for n in sizes:
                cfg = with_agents(base, n, seed=seed)
                if quick:
                    cfg = _quick(cfg, n)
                key = f"estimate-seed{seed}-N{n}"
                tag = _fingerprint(cfg)
                hit = cache.load(key, tag, dims)
                if hit is None:
                    _log(quiet, f"reuse: seed {seed}: estimating a with N = {n}")
                    _, sol, summary = solve_config(cfg, exact=False)
                    sample = (np.asarray(sol.x0)[:DEFAULT_SAMPLE], np.asarray(sol.theta)[:DEFAULT_SAMPLE])
                    hit = (sol.a, _clean(summary), FittedStart.fit(sol.x0, sol.theta), sample)
                    cache.save(key, tag, *hit)
                else:
                    _log(quiet, f"reuse: seed {seed}: the estimate with N = {n} from the cache")
                a_star[n], summary, starts[n], samples[n] = hit
                if reuse_start == "initial":
                    starts[n] = None
                a_store[f"a_seed{seed}_N{n}"] = a_star[n]
                estimates[n] = {"converged": summary["converged"], "outer_iterations": summary["outer_iterations"]}
                w.json(f"{key}.json", summary)
            fitted = [arr for n in sizes if starts[n] is not None for arr in starts[n].arrays().values()]
            # the reuses' preconditioners are functions of their estimates' solved agents (and the settings)
            curvature = [arr for n in sizes for arr in samples[n]] if wants_preconditioner(test_cfg) else []
            tag = _fingerprint(test_cfg, *(a_star[n] for n in sizes), *fitted, *curvature)
            result = cache.load_json(f"seed{seed}", tag)
            if result is None or (seed == seeds[0] and cache.load_arrays(f"trajectories-seed{seed}", tag) is None):
                x0 = problem.initial.sample(test_agents, test_seed)
                z, z_avg, passes, passes_avg, worst, labels = {}, {}, {}, {}, {}, {}
                programs: dict = {}  # the seed's reuses share one problem and swarm: each program compiles once
                for n in sizes:
                    _log(quiet, f"reuse: seed {seed}: primal only for {test_agents} fresh agents with a*_{n}")
                    pre = curvature_preconditioner(test_cfg, problem, *samples[n], a_star[n])
                    labels[n] = precondition_label(pre, timed=False)  # a result compared across runs
                    sol = reuse(problem, a_star[n], x0, test_cfg, start=starts[n], programs=programs, precondition=pre)
                    z[n], passes[n] = sol.states, sol.outer_iterations
                    worst[n] = sol.final["worst_agent_grad_norm"]
                    sol_avg = reuse(
                        problem, a_star[n], x0, averaged_cfg, start=starts[n], programs=programs, precondition=pre
                    )
                    z_avg[n], passes_avg[n] = sol_avg.states, sol_avg.outer_iterations

                def rel(x, y):
                    return float(np.linalg.norm(x - y) / np.linalg.norm(y))

                result = {
                    "seed": seed,
                    "estimates": {str(n): estimates[n] for n in sizes},
                    "rel_trajectory_difference": [rel(z[n], z[ref_n]) for n in sizes],
                    "rel_trajectory_difference_averaged": [rel(z_avg[n], z_avg[ref_n]) for n in sizes],
                    "rel_a_difference": [rel(a_star[n], a_star[ref_n]) for n in sizes],
                    "reference_averaged_vs_agents": rel(z_avg[ref_n], z[ref_n]),
                    "reuse_passes": [passes[n] for n in sizes],
                    "reuse_passes_averaged": [passes_avg[n] for n in sizes],
                    "reuse_worst_agent_grad_norm": [worst[n] for n in sizes],
                    "reuse_precondition": [labels[n] for n in sizes],
                }
                cache.save_json(f"seed{seed}", tag, result)
                if seed == seeds[0]:
                    cache.save_arrays(f"trajectories-seed{seed}", tag, {f"N{n}": z[n] for n in sizes})
            else:
                _log(quiet, f"reuse: seed {seed}: its reuses from the cache")
            if seed == seeds[0]:
                kept = cache.load_arrays(f"trajectories-seed{seed}", tag)
                trajs = {n: kept[f"N{n}"] for n in sizes}
            per_seed.append(result)
            w.json(f"seed{seed}.json", result)
            _log(quiet, f"reuse: seed {seed}: " + _reuse_line(result, sizes))
        keys = ("rel_trajectory_difference", "rel_trajectory_difference_averaged", "rel_a_difference")
        stats = {
            key: {
                "mean": np.mean([s[key] for s in per_seed], axis=0).tolist(),
                "std": np.std([s[key] for s in per_seed], axis=0).tolist(),
            }
            for key in keys
        }
        results = {
            "sizes": list(sizes),
            "test_agents": test_agents,
            "seeds": list(seeds),
            "reuse_rule": {"stop": "agents", "tol": test_cfg.solver.tol},
            "reuse_overrides": list(reuse_overrides),
            "reuse_primal": test_cfg.solver.primal_name(reuse=True),
            "reuse_start": reuse_start,
            "reuse_precondition": test_cfg.solver.precondition,
            "per_seed": per_seed,
            **stats,
            "reference_averaged_vs_agents": float(np.mean([s["reference_averaged_vs_agents"] for s in per_seed])),
            "paper": {"sizes": [100, 400, 800], "rel_trajectory_difference": [0.0302, 0.0301, 0.0304]},
        }
        _io.write_npz(w.path("a_star.npz"), a_store, {"format": "mfcx.reuse-a", "version": 2})
        w.json("metrics.json", results)
        if plots:
            from . import plots as pl

            target = test_cfg.problem.target[:3]
            traj_runs = np.array([s["rel_trajectory_difference"] for s in per_seed])
            a_runs = np.array([s["rel_a_difference"] for s in per_seed])
            pl.save_all(pl.reuse_summary(list(sizes), traj_runs, a_runs), w.tmp, "reuse")
            pl.save_all(pl.reuse_trajectories(trajs, target), w.tmp, "reuse-trajectories")
            pl.save(
                pl.trajectories(trajs[sizes[0]], target, title=f"{test_agents} fresh agents, a* from N = {sizes[0]}"),
                w.path(f"trajectories-a{sizes[0]}.png"),
            )
        w.commit()
    cache.remove()
    return results


def _fingerprint(cfg: RunConfig, *arrays: np.ndarray) -> str:
    """What a cached result of a config depends on: its problem's fingerprint, its solver settings (and those of a
    reuse) and the given arrays (the prices a reuse is given)."""
    import hashlib
    import json

    solvers = [build_solver(cfg.solver, reuse=r).settings() for r in (False, True)]
    h = hashlib.sha256(build_problem(cfg).fingerprint().encode())
    settings = [*_clean(solvers), cfg.solver.precision, cfg.problem.agents]
    settings += [cfg.solver.precondition, cfg.solver.precondition_floor]  # a reuse's L-BFGS preconditioner
    h.update(json.dumps(settings, sort_keys=True).encode())
    for arr in arrays:
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()


class _Cache:
    """Finished pieces of a long experiment, each stored with the fingerprint of what it depends on (a piece whose
    fingerprint differs is computed again). Arrays as .npz (no pickles), results as JSON."""

    def __init__(self, folder: Path):
        self.folder = folder

    def _meta(self, name: str) -> dict | None:
        try:
            return _io.read_meta(self.folder / f"{name}.npz")
        except (OSError, ValueError):
            return None

    def save(
        self, name: str, tag: str, a: np.ndarray, summary: dict, start: FittedStart, sample: tuple[np.ndarray, ...]
    ) -> None:
        """An estimate: its a, its summary, the warm start fitted to its solved agents and the initial states and
        controls of its first solved agents (``sample``: what its reuses' preconditioner is computed from)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        _io.write_json(self.folder / f"{name}.json", {"tag": tag, "summary": summary, "start": start.describe()})
        arrays = {"a": a} | {f"start_{k}": arr for k, arr in start.arrays().items()}
        arrays |= {"sample_x0": sample[0], "sample_theta": sample[1]}
        _io.write_npz(self.folder / f"{name}.npz", arrays, {"format": "mfcx.reuse-cache", "version": 3, "tag": tag})

    def load(self, name: str, tag: str, dims: tuple[int, int, int, int]) -> tuple | None:
        """An estimate saved by :meth:`save`: (a, summary, start, sample); None: none, another tag, or an earlier
        release's (without its start or its sample); ``dims``: (n, r, d, q)."""
        entry = self.load_json(name, tag, key=None)
        meta = self._meta(name) or {}
        if entry is None or meta.get("tag") != tag or meta.get("version") != 3:
            return None
        n, r, d, q = dims
        schema = {"a": ((n, r), "f"), "start_mean": ((d,), "f"), "start_scale": ((d,), "f")}
        schema["start_coef"] = ((d + 1, n * q), "f")
        schema |= {"sample_x0": (("m", d), "f"), "sample_theta": (("m", n, q), "f")}
        arrays, _ = _io.read_npz(self.folder / f"{name}.npz", "mfcx.reuse-cache", schema, versions=(3,))
        fitted = {k[len("start_") :]: arrays[k] for k in schema if k.startswith("start_")}
        start = FittedStart.from_arrays(fitted, entry["start"])
        return arrays["a"], entry["summary"], start, (arrays["sample_x0"], arrays["sample_theta"])

    def save_json(self, name: str, tag: str, data: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        _io.write_json(self.folder / f"{name}.json", {"tag": tag, "result": data})

    def load_json(self, name: str, tag: str, key: str | None = "result") -> dict | None:
        """The entry ``key`` of a JSON piece with this tag (``key`` None: the whole piece)."""
        import json

        try:
            data = json.loads((self.folder / f"{name}.json").read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("tag") != tag:
            return None
        return data if key is None else data.get(key)

    def save_arrays(self, name: str, tag: str, arrays: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        _io.write_npz(self.folder / f"{name}.npz", arrays, {"format": "mfcx.reuse-cache", "version": 1, "tag": tag})

    def load_arrays(self, name: str, tag: str) -> dict | None:
        if (self._meta(name) or {}).get("tag") != tag:
            return None
        names = _io.entry_names(self.folder / f"{name}.npz") - {_io.META_KEY}
        arrays, _ = _io.read_npz(
            self.folder / f"{name}.npz", "mfcx.reuse-cache", {k: ((None, None, None), "f") for k in names}
        )
        return arrays

    def remove(self) -> None:
        import shutil

        shutil.rmtree(self.folder, ignore_errors=True)


def _reuse_line(result: dict, sizes) -> str:
    """One seed's reuse differences on one line, per estimate size."""
    parts = [
        f"a*_{n}: trajectories {t:.4f} (averaged rule {tt:.4f}), a {a:.4f}"
        for n, t, tt, a in zip(
            sizes,
            result["rel_trajectory_difference"],
            result["rel_trajectory_difference_averaged"],
            result["rel_a_difference"],
            strict=True,
        )
    ]
    return "; ".join(parts[:-1]) + f"; reference averaged vs agents rule {result['reference_averaged_vs_agents']:.4f}"


def run_experiment(
    name: str,
    out: Path,
    *,
    quick: bool = False,
    force: bool = False,
    quiet: bool = False,
    plots: bool = True,
    **reuse_options,
) -> dict:
    """Run experiment ``name`` into ``out``; ``reuse_options`` (``seeds``, ``reuse_overrides``) are the reuse
    experiment's own (:func:`run_reuse`), refused for the others."""
    if reuse_options and name != "reuse":
        raise ValueError(f"experiment {name}: options {sorted(reuse_options)} are only for the reuse experiment")
    if name == "di-1k":
        return run_solve_case(name, "double-integrator", 1000, out, quick=quick, force=force, quiet=quiet, plots=plots)
    if name == "quad-1k":
        return run_solve_case(name, "quadrotor", 1000, out, quick=quick, force=force, quiet=quiet, plots=plots)
    if name == "quad-5k":
        return run_solve_case(name, "quadrotor", 5000, out, quick=quick, force=force, quiet=quiet, plots=plots)
    if name == "coupled-vs-pd":
        return run_coupled_vs_pd(out, quick=quick, force=force, quiet=quiet, plots=plots)
    if name == "reuse":
        return run_reuse(out, quick=quick, force=force, quiet=quiet, plots=plots, **reuse_options)
    if name == "interaction-timing":
        rows = run_interaction_timing(
            out, sizes=(100, 300) if quick else (100, 1_000, 10_000, 100_000), force=force, plots=plots, quiet=quiet
        )
        return {"rows": rows}
    if name == "kernel-fit":
        return run_kernel_fit(out, iterations=200 if quick else 50_000, force=force, quiet=quiet, plots=plots)
    raise ValueError(f"experiment: unknown experiment {name!r} (expected one of {', '.join(EXPERIMENTS)})")


def _clean(obj):
    from ._pipeline import _jsonable

    return _jsonable(obj)
