"""Every paper experiment at toy size (``mfcx experiment NAME --quick``, one process each, as a user runs it),
checked against the data it writes: summaries against their solution.npz and history.csv (test_metrics), shapes
and agent counts, the reuse experiment's relative differences recomputed from its a_star.npz, the coupled-vs-pd
records against their histories, the timing rows against a numpy interaction and the kernel fit's MSE against its
features.npz (test_commands). The figures' content is test_plots' business; here they must exist."""

import json

import numpy as np
import pytest
from PIL import Image

from helpers import mfcx
from mfcx import Preconditioner, mean_curvature
from mfcx._run_files import load_solution
from test_commands import check_fit_report, check_timing
from test_metrics import check_summary_against_history, check_summary_against_solution, read_csv

QUICK_AGENTS = 16  # a solve case's --quick swarm
QUICK_OUTER = 3  # and its outer iterations
STEPS = 10  # --quick: the presets' n = 50 cut to mfcx._experiments.QUICK_STEPS
TOL = 0.5


def printed(stdout: str) -> dict[str, str]:
    """The ``key value`` lines an experiment prints."""
    return dict(parts for line in stdout.splitlines() if len(parts := line.split(maxsplit=1)) == 2)


def check_solve_case(out, stdout: str, name: str) -> None:
    d, q = (6, 3) if name == "di-1k" else (12, 4)
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads((out / "metrics.json").read_text()) == summary
    z = load_solution(out / "solution.npz")[0]
    assert z["x0"].shape == (QUICK_AGENTS, d) and z["theta"].shape == (QUICK_AGENTS, STEPS, q)
    assert z["states"].shape == (QUICK_AGENTS, STEPS + 1, d)
    np.testing.assert_array_equal(z["states"][:, 0], z["x0"].astype(np.float32))  # a float32 run starts at x0
    check_summary_against_solution(summary, z["states"], obstacles=name == "di-1k")
    history = read_csv(out / "history.csv")
    check_summary_against_history(summary, history)
    assert len(history) == QUICK_OUTER or summary["converged"]
    with np.load(out / "dual.npz", allow_pickle=False) as dual:
        np.testing.assert_array_equal(dual["a"], z["a"])
    assert f"agents = {QUICK_AGENTS}" in (out / "config.toml").read_text()
    assert printed(stdout)["agents"] == str(QUICK_AGENTS)
    assert float(printed(stdout)["mean_final_distance"]) == summary["mean_final_distance"]
    for stem in ("trajectories", "criteria", "distances", "dual", "kernel"):
        assert (out / "figures" / f"{stem}.png").is_file() and (out / "figures" / f"{stem}.svg").is_file(), stem
    with Image.open(out / "figures" / "animation.gif") as im:
        assert im.n_frames == STEPS + 1  # every step (<= 51 frames)


def check_coupled_vs_pd(out, stdout: str) -> None:
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sizes"] == [6] and [case["N"] for case in metrics["cases"]] == [6]
    case = metrics["cases"][0]
    histories = json.loads((out / "history-N6.json").read_text())
    caps = {"primal-dual": 5, "coupled-expanded": 20, "coupled-exact": 20}  # --quick: outer / L-BFGS iterations
    assert set(histories) == set(caps)
    for method, hist in histories.items():
        rec = case[method]
        assert rec["iterations"] == len(hist) and [h["iteration"] for h in hist] == list(range(1, len(hist) + 1))
        last = hist[-1]
        if method == "primal-dual":
            done = last["primal_grad_norm"] <= TOL and last["dual_residual"] < TOL and last["mfc_grad_norm"] < TOL
        else:
            done = last["grad_norm"] < TOL
        assert rec["converged"] == done, method
        assert done or len(hist) == caps[method], method
        times = [h["wall_time_s"] for h in hist]
        assert times == sorted(times) and times[-1] <= rec["wall_time_s"], method  # cumulative, within the run
        # the time to tolerance adds the expansion's checks and refits (none in the exact form)
        assert rec["time_s"] == rec["wall_time_s"] + rec["expansion_time_s"], method
        assert rec["expansion_time_s"] > 0 if method != "coupled-exact" else rec["expansion_time_s"] == 0, method
    assert (out / "gradnorm-N6.png").is_file() and (out / "gradnorm-N6.svg").is_file()


def check_reuse(out, stdout: str) -> None:
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sizes"] == [6, 10] and metrics["test_agents"] == 10 and metrics["seeds"] == [1]
    with np.load(out / "a_star.npz", allow_pickle=False) as z:
        assert sorted(k for k in z.files if k != "__meta__") == ["a_seed1_N10", "a_seed1_N6"]
        a = {n: z[f"a_seed1_N{n}"].astype(np.float64) for n in (6, 10)}
    assert all(x.shape == (STEPS, 100) for x in a.values())  # n steps x r features (the Nystrom prior's)
    ref = a[10]  # the largest estimate is the reference
    rel_a = [np.linalg.norm(a[n] - ref) / np.linalg.norm(ref) for n in (6, 10)]
    (seed,) = metrics["per_seed"]
    # computed in float32 by the experiment, in float64 here: measured 6e-8 relative
    np.testing.assert_allclose(seed["rel_a_difference"], rel_a, rtol=1e-6)
    np.testing.assert_allclose(metrics["rel_a_difference"]["mean"], rel_a, rtol=1e-6)  # one seed: its values
    assert metrics["rel_a_difference"]["std"] == [0.0, 0.0]
    assert rel_a[0] > 0.01  # two estimates from different swarms differ
    for key in ("rel_trajectory_difference", "rel_trajectory_difference_averaged"):
        rel_z = seed[key]  # the trajectories themselves are not written: only their shape
        assert rel_z[-1] == 0.0 and 0 < rel_z[0] < np.inf, key
    assert 0 <= seed["reference_averaged_vs_agents"] < np.inf
    assert metrics["reuse_rule"]["stop"] == "agents" and metrics["reuse_start"] == "fitted"
    # each reuse preconditioned by its own estimate's solved agents (all 6 and 10 of them), as `mfcx reuse` is
    assert metrics["reuse_precondition"] == "auto"
    assert [p["agents"] for p in seed["reuse_precondition"]] == [6, 10]
    assert seed["reuse_precondition"][0]["sha256"] != seed["reuse_precondition"][1]["sha256"]
    assert json.loads((out / "seed1.json").read_text()) == seed
    assert not (out.parent / f".{out.name}.cache").exists()  # the finished pieces' cache is gone once out is written
    for n in (6, 10):
        est = json.loads((out / f"estimate-seed1-N{n}.json").read_text())
        assert est["agents"] == n and est["expansion"]["tol"] == 0  # the estimates share the prior's features
        assert est["outer_iterations"] == QUICK_OUTER or est["converged"]
        assert len(est["min_pair_distance_per_step"]) == STEPS
    for name in ("reuse.png", "reuse.svg", "reuse-trajectories.png", "reuse-trajectories.svg", "trajectories-a6.png"):
        assert (out / name).is_file(), name


def check_interaction_timing(out, stdout: str) -> None:
    check_timing(out / "timing.json", [100, 300])
    assert (out / "timing.png").is_file() and (out / "timing.svg").is_file()


def check_kernel_fit(out, stdout: str) -> None:
    report = check_fit_report(out, 200)
    assert float(printed(stdout)["validation_mse"]) == report["validation_mse"]
    assert (out / "kernel.png").is_file()


@pytest.mark.parametrize(
    "name",
    [
        "di-1k",
        # at toy size quad-1k and quad-5k are di-1k's code path with another preset and agent count: run by
        # `pytest -m slow`
        pytest.param("quad-1k", marks=pytest.mark.slow),
        pytest.param("quad-5k", marks=pytest.mark.slow),
        # 23-31 s on 2 cores: by `pytest -m slow` (its two solvers' command lines run by default in test_commands
        # and test_cli; benchmarks/solve.py runs the comparison itself)
        pytest.param("coupled-vs-pd", marks=pytest.mark.slow),
        # the reuse experiment's command line, its estimates, reuses and results (check_reuse); its cache after an
        # interruption by `pytest -m slow` (test_an_interrupted_reuse_experiment_goes_on_from_its_cache)
        "reuse",
        "interaction-timing",
        "kernel-fit",
    ],
)
def test_every_experiment_runs_at_toy_size(tmp_path, name):
    out = tmp_path / name
    res = mfcx("experiment", name, "--quick", "--quiet", "--out", str(out))
    assert res.returncode == 0, res.stderr
    meta = json.loads((out / "meta.json").read_text())  # every results folder records what made it
    assert "jax" in meta["versions"] and meta["device"]["platform"] == "cpu" and meta["command"][1] == "experiment"
    if name in ("di-1k", "quad-1k", "quad-5k"):
        check_solve_case(out, res.stdout, name)
    else:
        {
            "coupled-vs-pd": check_coupled_vs_pd,
            "reuse": check_reuse,
            "interaction-timing": check_interaction_timing,
            "kernel-fit": check_kernel_fit,
        }[name](out, res.stdout)
    assert f"results                          {out}" in res.stdout


@pytest.mark.slow  # two reuse experiments (80 s on 2 cores); the experiment itself runs by default (above)
def test_an_interrupted_reuse_experiment_goes_on_from_its_cache(tmp_path, monkeypatch):
    """A reuse experiment stopped after its estimates (here: the first reuse raises) keeps them in its cache; run
    again, it takes them from there (no solve) and ends with the same metrics as a run that was never stopped."""
    from mfcx import _experiments as ex

    fresh = ex.run_reuse(tmp_path / "fresh", quick=True, force=False, quiet=True, plots=False)
    real_reuse, real_solve = ex.reuse, ex.solve_config

    def broken(*args, **kw):
        raise KeyboardInterrupt

    out = tmp_path / "stopped"
    monkeypatch.setattr(ex, "reuse", broken)
    with pytest.raises(KeyboardInterrupt):
        ex.run_reuse(out, quick=True, force=False, quiet=True, plots=False)
    cache = tmp_path / ".stopped.cache"
    assert not out.exists() and sorted(p.name for p in cache.iterdir()) == [
        "estimate-seed1-N10.json",
        "estimate-seed1-N10.npz",
        "estimate-seed1-N6.json",
        "estimate-seed1-N6.npz",
    ]
    monkeypatch.setattr(ex, "reuse", real_reuse)
    monkeypatch.setattr(ex, "solve_config", broken)  # a solve now would fail the test: the estimates are cached
    again = ex.run_reuse(out, quick=True, force=False, quiet=True, plots=True)  # with its figures
    assert again == fresh and not cache.exists()
    check_reuse(out, "")
    # a cache of other settings is not used: a changed config solves again
    monkeypatch.setattr(ex, "solve_config", real_solve)
    start = ex.FittedStart.fit(np.zeros((2, 12)), np.zeros((2, 10, 4)))
    sample = (np.ones((2, 12)), np.full((2, 10, 4), 2.0))
    ex._Cache(cache).save("estimate-seed1-N6", "another-tag", np.zeros((10, 100)), {"converged": True}, start, sample)
    assert ex._Cache(cache).load("estimate-seed1-N6", "the-tag", (10, 100, 12, 4)) is None
    kept = ex._Cache(cache).load("estimate-seed1-N6", "another-tag", (10, 100, 12, 4))
    assert kept is not None and all(np.array_equal(x, y) for x, y in zip(kept[3], sample, strict=True))
    # the previous release's estimate (version 2: without the solved agents its reuses' preconditioner needs)
    arrays = {"a": np.zeros((10, 100))} | {f"start_{k}": v for k, v in start.arrays().items()}
    ex._io.write_npz(
        cache / "estimate-seed1-N6.npz", arrays, {"format": "mfcx.reuse-cache", "version": 2, "tag": "another-tag"}
    )
    assert ex._Cache(cache).load("estimate-seed1-N6", "another-tag", (10, 100, 12, 4)) is None
    # an earlier release's estimate (version 1: its a alone, no start) is solved again
    mfcx_io = ex._io
    mfcx_io.write_npz(
        cache / "estimate-seed1-N6.npz",
        {"a": np.zeros((10, 100))},
        {"format": "mfcx.reuse-cache", "version": 1, "tag": "another-tag"},
    )
    assert ex._Cache(cache).load("estimate-seed1-N6", "another-tag", (10, 100, 12, 4)) is None


def test_reuse_settings_change_the_reuses_and_not_the_estimates(tmp_path, monkeypatch):
    """``reuse_overrides`` (``--reuse-set``) reach the primal-only reuses alone: the estimates keep the preset's
    solver, and the fresh agents' reuses get the override (here iLQR) and the chosen seeds."""
    from types import SimpleNamespace

    from mfcx import _experiments as ex

    seen = {"estimates": [], "reuses": []}

    def fake_estimate(cfg, exact):  # the estimate's config is what is checked; its a is never compared here
        seen["estimates"].append((cfg.solver.primal_name(), cfg.problem.seed))
        problem = ex.build_problem(cfg)
        agents, d, q = cfg.problem.agents, problem.dynamics.state_dim, problem.dynamics.control_dim
        sol = SimpleNamespace(
            a=np.zeros((problem.n, problem.r)), x0=np.eye(agents, d), theta=np.ones((agents, problem.n, q))
        )
        return problem, sol, {"converged": True, "outer_iterations": 1}

    def stop_at_reuse(problem, a, x0, cfg, progress=None, start=None, programs=None, precondition=None):
        seen["reuses"].append((cfg.solver.primal_name(reuse=True), cfg.problem.seed, start.agents))
        np.testing.assert_allclose(start(x0), 1.0)  # the map fitted to the estimate's agents (all controls 1)
        seen["precondition"], seen["problem"], seen["a"] = precondition, problem, a
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "solve_config", fake_estimate)
    monkeypatch.setattr(ex, "reuse", stop_at_reuse)
    with pytest.raises(KeyboardInterrupt):
        ex.run_reuse(
            tmp_path / "r", quick=True, force=False, quiet=True, plots=False, seeds=(7,),
            reuse_overrides=('solver.primal="ilqr"',),
        )  # fmt: skip
    assert seen["estimates"] == [("lbfgs", 7), ("lbfgs", 7)]  # N = 6 and 10, the preset's solver
    assert seen["reuses"] == [("ilqr", 10_007, 6)]  # the fresh agents' seed, started from a*_6's 6 solved agents
    assert seen["precondition"] is None  # iLQR runs no L-BFGS to precondition
    # the default reuse (L-BFGS, then iLQR) is preconditioned, as `mfcx reuse` is, by the mean curvature of its own
    # estimate's solved agents at its a (computed here again, independently, from what the fake estimate returned)
    with pytest.raises(KeyboardInterrupt):
        ex.run_reuse(tmp_path / "d", quick=True, force=False, quiet=True, plots=False, seeds=(7,))
    pre, problem = seen["precondition"], seen["problem"]
    d, q = problem.dynamics.state_dim, problem.dynamics.control_dim
    expected = mean_curvature(problem, np.eye(6, d), np.ones((6, problem.n, q)), seen["a"])  # a*_6's solved agents
    assert isinstance(pre, Preconditioner) and pre.agents == 6 and pre == expected
    with pytest.raises(KeyboardInterrupt):
        ex.run_reuse(
            tmp_path / "n", quick=True, force=False, quiet=True, plots=False, seeds=(7,),
            reuse_overrides=('solver.precondition="none"',),
        )  # fmt: skip
    assert seen["precondition"] is None
    with pytest.raises(ValueError, match="only for the reuse experiment"):
        ex.run_experiment("quad-1k", tmp_path / "q", quick=True, seeds=(1,))
    seen["estimates"].clear()
    with pytest.raises(ValueError, match=r"solver\.primal"):  # refused before any estimate, nothing written
        ex.run_reuse(
            tmp_path / "bad", quick=True, force=False, quiet=True, plots=False, reuse_overrides=("solver.primal=1",)
        )
    assert seen["estimates"] == [] and not (tmp_path / "bad").exists()


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["experiment", "quad-1k", "--seeds", "1,2"], ("--seeds, --reuse-set and --reuse-start", "quad-1k")),
        (["experiment", "di-1k", "--reuse-start", "initial"], ("only for the reuse experiment", "di-1k")),
        (["experiment", "reuse", "--seeds", "1,x"], ("--seeds", "integers")),
        (["experiment", "reuse", "--seeds", "1,1"], ("--seeds", "distinct")),
        (["experiment", "reuse", "--reuse-set", "problem.agents=5"], ("--reuse-set problem.agents", "solver.*")),
    ],
)
def test_reuse_experiment_options_are_refused_where_they_do_not_apply(tmp_path, argv, fragments):
    from helpers import assert_one_line_refusal, cli_in_process

    rc, err, _ = cli_in_process([*argv, "--out", str(tmp_path / "x")])
    assert_one_line_refusal(rc, err, *fragments)
    assert not (tmp_path / "x").exists()


def test_the_reuses_of_one_problem_share_their_compiled_programs_with_the_same_result(monkeypatch):
    """The reuse experiment's reuses of one seed (one problem, one swarm; another a and start each) take the
    per-agent programs the first one compiled (``reuse(programs=...)``): the backend prepares none for the second,
    whose result is, bit for bit, that of a reuse compiled on its own; a reuse of other settings (the averaged
    rule) prepares its own."""
    from dataclasses import replace

    from helpers import record_prepares
    from mfcx import FittedStart
    from mfcx._config import apply_overrides
    from mfcx._pipeline import build_problem, reuse
    from mfcx._presets import PRESETS, with_agents

    cfg = with_agents(PRESETS["quadrotor"], 6, seed=3)
    cfg = apply_overrides(cfg, ["problem.n=8", "expansion.tol=0", "solver.max_outer=3", "solver.lbfgs.iterations=3"])
    averaged = replace(cfg, solver=replace(cfg.solver, stop="averaged"))
    problem = build_problem(cfg)
    x0 = np.asarray(problem.initial.sample(6, 3))
    rng = np.random.default_rng(0)
    a1, a2 = (rng.normal(scale=5.0, size=(problem.n, problem.r)) for _ in range(2))
    start = FittedStart.fit(x0, rng.normal(9.81 / 4, 0.1, size=(6, problem.n, 4)))
    prepared = record_prepares(monkeypatch)
    programs: dict = {}
    reuse(problem, a1, x0, cfg, programs=programs)
    first = len(prepared)
    assert first > 0
    shared = reuse(problem, a2, x0, cfg, start=start, programs=programs)
    assert len(prepared) == first  # nothing prepared (traced, compiled) again
    alone = reuse(problem, a2, x0, cfg, start=start)
    assert len(prepared) == 2 * first
    np.testing.assert_array_equal(shared.theta, alone.theta)
    assert [r["objective_Jr"] for r in shared.history] == [r["objective_Jr"] for r in alone.history]
    reuse(problem, a2, x0, averaged, start=start, programs=programs)
    assert len(prepared) > 2 * first  # the averaged rule's programs (its primal step) are not the agents' rule's
    # a preconditioned L-BFGS (the experiment's reuses: each its own estimate's curvature) is another program: the
    # shared cache never hands it the unpreconditioned one (whose result differs)
    P = Preconditioner(np.diag(np.linspace(0.5, 2.0, problem.n * problem.dynamics.control_dim)))
    before = len(prepared)
    pre = reuse(problem, a2, x0, cfg, start=start, programs=programs, precondition=P)
    assert len(prepared) > before and not np.array_equal(pre.theta, alone.theta)
