"""``mfcx fit-kernel``, ``mfcx interaction-timing`` and ``mfcx experiment``: results folders, not runs."""

from __future__ import annotations

import argparse

from .. import cli as _cli  # the package: see "Patching" in its docstring
from ._common import UsageError, _can_draw, _floats, _ints, _mode, _out_dir, _write_history_log, _write_meta
from ._reuse import check_reuse_keys


def cmd_fit_kernel(args: argparse.Namespace) -> int:
    from .. import _validate as v

    mode = _mode(args)
    for name, val in (("--sigma", args.sigma), ("--c", args.c), ("--beta", args.beta)):
        v.positive(name, val)
    v.positive_int("--iterations", args.iterations)
    v.positive_int("--seed", args.seed, minimum=0)
    lower = _floats(args.lower, "--lower", 3) if args.lower else None
    upper = _floats(args.upper, "--upper", 3) if args.upper else None
    out = _out_dir(args, "kernel-fit")
    plots = not args.no_plots and _can_draw()
    _cli.configure_jax("float32")
    from .._experiments import run_kernel_fit
    from .._progress import Progress

    with Progress(args.iterations, 0.0, mode=mode, label="fit-kernel") as progress:
        progress.note(f"mfcx fit-kernel: {args.kernel} kernel, {args.iterations} iterations, writing {out}")
        report = run_kernel_fit(
            out,
            kernel=args.kernel,
            sigma=args.sigma,
            c=args.c,
            beta=args.beta,
            lower=lower,
            upper=upper,
            iterations=args.iterations,
            seed=args.seed,
            force=args.force,
            quiet=True,
            progress=lambda i, loss: progress({"iteration": i, "loss": loss}),
            plots=plots,
        )
    _write_history_log(out / "log.txt", progress.history)
    _write_meta(out, args.seed)
    for k in (
        "validation_mse",
        "validation_rel_mse",
        "validation_mse_local",
        "validation_rel_mse_local",
        "gradient_rel_error",
        "fit_time_s",
    ):
        if k in report:
            print(f"{k:28s} {report[k]:.4g}")
    print(f"weights                      {out / 'features.npz'}")
    return 0


def cmd_interaction_timing(args: argparse.Namespace) -> int:
    sizes = _ints(args.sizes, "--sizes")
    out = _out_dir(args, "interaction-timing")
    plots = not args.no_plots and _can_draw()
    _cli.configure_jax("float32")
    from .._experiments import run_interaction_timing

    rows = run_interaction_timing(out, sizes=sizes, force=args.force, plots=plots)
    _write_meta(out, None)
    print(f"{'N':>8s} {'exact (s)':>11s} {'expanded (s)':>13s} {'ratio':>9s} {'rel. error':>11s}")
    for r in rows:
        print(f"{r['N']:8d} {r['exact_s']:11.4g} {r['expanded_s']:13.4g} {r['ratio']:9.3g} {r['rel_error']:11.3g}")
    print(f"results                      {out}")
    return 0


def _seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: distinct non-negative integers, comma-separated."""
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if any(x < 0 for x in out) or len(set(out)) != len(out):
        raise UsageError(f"--seeds: expected distinct integers >= 0, got {text!r}")
    return out


def cmd_experiment(args: argparse.Namespace) -> int:
    from .._experiments import EXPERIMENTS, run_experiment

    if args.name not in EXPERIMENTS:
        raise ValueError(f"experiment: unknown experiment {args.name!r} (expected one of {', '.join(EXPERIMENTS)})")
    options: dict = {}
    if args.seeds is not None or args.reuse_set or args.reuse_start is not None:
        if args.name != "reuse":
            raise UsageError(
                f"--seeds, --reuse-set and --reuse-start: only for the reuse experiment, not {args.name!r}"
            )
        if args.reuse_start is not None:
            options["reuse_start"] = args.reuse_start
        if args.seeds is not None:
            options["seeds"] = _seeds(args.seeds)
        if args.reuse_set:
            check_reuse_keys(args.reuse_set, "--reuse-set")
            options["reuse_overrides"] = tuple(args.reuse_set)
    out = _out_dir(args, args.name)
    plots = not args.no_plots and _can_draw()
    _cli.configure_jax("float32")
    result = run_experiment(
        args.name, out, quick=args.quick, force=args.force, quiet=args.quiet, plots=plots, **options
    )
    _write_meta(out, None)
    for k, val in result.items():
        if isinstance(val, (int, float, str, bool)):
            print(f"{k:32s} {val}")
    print(f"results                          {out}")
    return 0
