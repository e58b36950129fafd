"""A reuse streamed shard by shard (issue 11 item 4): each shard is the reuse of its own agents, the whole swarm's
metrics are those of all its agents together, an interrupted stream resumes to the same result, and the command
line streams with ``--shard-agents``.

Truth: each shard's own reuse (``PrimalDual.solve`` of its agents with the same a), the coupled objective J_r of
all agents at once (:func:`mfcx.coupled_objective`, O(N) features summed in one pass over every agent), and
numpy over all the agents' final states.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from helpers import mfcx as run_mfcx
from helpers import record_prepares
from mfcx import _stream
from mfcx._metrics import distance_to_target
from mfcx._pipeline import build_problem
from mfcx._presets import PRESETS, with_agents
from test_metrics import inside_paper_boxes

N_AGENTS, SHARD, SAMPLE, SEED = 12, 5, 7, 3


@pytest.fixture(scope="module")
def case():
    with jax.enable_x64(True):
        cfg = with_agents(PRESETS["quadrotor"], N_AGENTS, SEED)
        cfg = dataclasses.replace(cfg, problem=dataclasses.replace(cfg.problem, n=10))
        problem = build_problem(cfg)
        est = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=5), max_outer=3)
        solved = est.solve(problem, problem.initial.sample(8, 0))  # a from 8 other agents
        solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=5), outer=mfcx.Reuse(), max_outer=4, stop="agents")
        yield problem, solved.a, solver, mfcx.FittedStart.fit(solved.x0, solved.theta)


def _stream_into(out, problem, a, solver, **kw):
    return _stream.stream_reuse(
        problem, a, solver, problem.initial, N_AGENTS, SEED, out, shard_agents=SHARD, sample=SAMPLE, **kw
    )


# from the start controls (a reuse's --start initial) and from the estimate's map for every shard (--start source;
# about 30 s each on 2 cores) by `pytest -m slow`: the default run streams from the fitted map, the first shard's
# after the first (here, the resumed stream below and the command line's)
@pytest.mark.parametrize(
    "warm",
    [pytest.param("initial", marks=pytest.mark.slow), pytest.param("source", marks=pytest.mark.slow), "fitted"],
)
def test_each_shard_is_the_reuse_of_its_agents_and_the_swarm_metrics_are_of_all_agents(
    tmp_path, case, warm, monkeypatch
):
    """Each shard: its own reuse from the problem's start controls, or from the warm start: the map fitted to the
    estimate's 8 agents for the first shard and, by default, the same kind of map fitted to the first shard's own
    solved agents (here recomputed from this test's own reuse of that shard) for the others. The shards of one size
    share their compiled programs: the stream prepares one set for its two shards of 5 agents and one for its last
    of 2."""
    problem, a, solver, fitted = case
    start = None if warm == "initial" else fitted
    learn = warm == "fitted"
    prepared = record_prepares(monkeypatch)
    with jax.enable_x64(True):
        sol, summary = _stream_into(tmp_path, problem, a, solver, start=start, learn_start=learn)
        streamed = list(prepared)
        assert len(set(streamed)) == 2 and len(streamed) % 2 == 0, streamed  # two sizes, one set each
        plan = _stream.StreamPlan(N_AGENTS, SHARD)
        index = json.loads((tmp_path / "agents" / "index.json").read_text())
        assert [e["agents"] for e in index["shards"]] == [[0, 5], [5, 10], [10, 12]]
        dims = (problem.dynamics.state_dim, problem.n, problem.dynamics.control_dim)
        x0s, thetas, states = [], [], []
        for k, entry in enumerate(index["shards"]):
            x0 = _stream.shard_states(problem.initial, plan, SEED, k)
            warm_map = start
            if learn and k > 0:  # fitted to the first shard's agents as this test solved them
                warm_map = mfcx.FittedStart.fit(x0s[0], thetas[0], ridge=start.ridge)
            theta0 = None if warm_map is None else warm_map(x0)
            before = len(prepared)
            own = solver.solve(problem, x0, a0=a, theta0=theta0)  # the shard's own reuse, apart from the stream
            assert len(prepared) - before == len(streamed) // 2  # what one shard compiles on its own
            arrays = _stream.read_shard(tmp_path / "agents", entry, dims)
            np.testing.assert_array_equal(arrays["x0"], x0)
            np.testing.assert_array_equal(arrays["theta"], own.theta)
            np.testing.assert_array_equal(arrays["states"], own.states)
            assert entry["passes"] == own.outer_iterations and entry["converged"] == own.converged
            x0s.append(x0), thetas.append(own.theta), states.append(own.states)
        x0, theta, states = (np.concatenate(x) for x in (x0s, thetas, states))
        assert len({tuple(r) for r in np.round(x0, 12)}) == N_AGENTS  # the shards drew different agents
        j_r = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(theta), "expanded"))
    assert summary["objective_Jr"] == pytest.approx(j_r, rel=1e-12)
    dist = distance_to_target(states[:, -1, :3], problem.terminal_cost.target)
    assert summary["mean_final_distance"] == pytest.approx(dist.mean(), rel=1e-12)
    assert summary["max_final_distance"] == pytest.approx(dist.max(), rel=1e-12)
    assert summary["fraction_within_0_5"] == np.mean(dist <= 0.5)
    keep = _stream.sample_indices(N_AGENTS, SAMPLE, SEED)  # the sample: those rows of the whole swarm
    assert keep.size == SAMPLE and summary["streamed"]["sample_agents"] == SAMPLE
    np.testing.assert_array_equal(sol.theta, theta[keep])
    np.testing.assert_array_equal(sol.states, states[keep])
    pos = states[keep][:, 1:, :3]
    pair = (
        np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.where(np.eye(SAMPLE, dtype=bool), np.inf, 0)[..., None]
    )
    assert summary["min_pair_distance"] == pytest.approx(pair.min(), rel=1e-6)
    assert summary["streamed"]["shards"] == 3 and summary["stopped"] in ("tolerance", "max_outer")
    learnt = summary["streamed"].get("start_after_first_shard")
    assert (learnt is not None) == learn and (not learn or (learnt["agents"], learnt["from_shard"]) == (SHARD, 0))


def test_an_interrupted_stream_resumes_to_the_uninterrupted_result_and_refuses_a_changed_shard(tmp_path, case):
    problem, a, solver, start = case
    with jax.enable_x64(True):
        full, full_summary = _stream_into(tmp_path / "full", problem, a, solver, start=start)
        cut = tmp_path / "cut"
        # stopped after the first pass of shard 1 (the poll before a shard lets it start; the one after its first
        # pass stops it): shard 1 keeps its checkpoint
        polls = []

        def stop_in_shard_1() -> bool:
            polls.append((cut / "agents" / "index.json").exists())
            return sum(polls) >= 2

        _, part_summary = _stream_into(cut, problem, a, solver, should_stop=stop_in_shard_1, start=start)
        assert part_summary["stopped"] == "interrupted" and part_summary["streamed"]["shards"] == 1
        assert (cut / "agents" / "current.npz").is_file()
        again, summary = _stream_into(cut, problem, a, solver, start=start)
        assert not (cut / "agents" / "current.npz").exists()
        assert summary == full_summary | {"streamed": summary["streamed"]}
        np.testing.assert_array_equal(again.theta, full.theta)
        # a shard file changed after it was indexed is refused by its digest; other settings by the index
        shard = tmp_path / "cut" / "agents" / "shard-00001.npz"
        blob = bytearray(shard.read_bytes())
        blob[len(blob) // 2] ^= 0xFF
        shard.write_bytes(bytes(blob))
        with pytest.raises(ValueError, match="SHA-256"):
            _stream_into(tmp_path / "cut", problem, a, solver, start=start)
        with pytest.raises(ValueError, match="another reuse"):  # the shards started from the fitted map
            _stream_into(tmp_path / "full", problem, a, solver)
        with pytest.raises(ValueError, match="another reuse"):  # ... the first shard's for the later ones
            _stream_into(tmp_path / "full", problem, a, solver, start=start, learn_start=False)
        with pytest.raises(ValueError, match="another reuse"):
            _stream.stream_reuse(
                problem, a, solver, problem.initial, N_AGENTS + 1, SEED, tmp_path / "full", shard_agents=SHARD
            )


def test_a_streamed_double_integrators_obstacle_counts_and_j_r_are_those_of_all_its_agents(tmp_path):
    """The paper's obstacles: the steps inside a box counted shard by shard (from each shard's trajectories) are
    those of the paper's closed boxes over all the agents together, and ``J_r`` (from the solver's own sums in
    each shard) is the coupled objective of all of them."""
    with jax.enable_x64(True):
        cfg = with_agents(PRESETS["double-integrator"], 7, SEED)
        cfg = dataclasses.replace(cfg, problem=dataclasses.replace(cfg.problem, n=10))
        problem = build_problem(cfg)
        a = np.zeros((problem.n, problem.r))  # agents alone: they fly straight through the boxes
        solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), outer=mfcx.Reuse(), max_outer=2, stop="agents")
        _sol, summary = _stream.stream_reuse(
            problem, a, solver, problem.initial, 7, SEED, tmp_path, shard_agents=3, sample=4
        )
        index = json.loads((tmp_path / "agents" / "index.json").read_text())
        dims = (problem.dynamics.state_dim, problem.n, problem.dynamics.control_dim)
        shards = [_stream.read_shard(tmp_path / "agents", e, dims) for e in index["shards"]]
        x0, theta, states = (np.concatenate([sh[k] for sh in shards]) for k in ("x0", "theta", "states"))
        j_r = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(theta), "expanded"))
    inside = inside_paper_boxes(states[:, 1:, :3])
    assert len(index["shards"]) == 3 and inside.any() and not inside.all()
    assert summary["agent_steps_in_obstacles"] == np.count_nonzero(inside)
    assert summary["agents_ever_in_obstacles"] == np.count_nonzero(inside.any(axis=1))
    assert summary["objective_Jr"] == pytest.approx(j_r, rel=1e-12)


def test_a_shards_checkpoint_waits_for_its_seconds_and_changes_no_iterate(tmp_path, case):
    # each pass's callback comes before that pass's checkpoint: it sees the checkpoints of the earlier passes
    problem, a, solver, start = case
    seen: dict[str, list[bool]] = {"every": [], "late": []}

    def watch(name):
        return lambda rec: seen[name].append((tmp_path / name / "agents" / "current.npz").is_file())

    with jax.enable_x64(True):
        every, every_summary = _stream_into(
            tmp_path / "every", problem, a, solver, start=start, checkpoint_every=1, checkpoint_seconds=0,
            callback=watch("every"),
        )  # fmt: skip
        late, late_summary = _stream_into(
            tmp_path / "late", problem, a, solver, start=start, checkpoint_every=1, callback=watch("late")
        )  # the default 60 s: the toy shards end first
    assert len(seen["every"]) == len(seen["late"]) > 3
    assert any(seen["every"]) and not any(seen["late"])
    np.testing.assert_array_equal(every.theta, late.theta)
    assert every_summary == late_summary | {"streamed": every_summary["streamed"]}


def test_the_command_line_streams_a_reuse_in_shards(tmp_path, toy_quad_run):
    out = tmp_path / "streamed"
    res = run_mfcx(
        "reuse", str(toy_quad_run), "--agents", "9", "--shard-agents", "4", "--sample", "5",
        "--out", str(out), "--no-plots",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("shard ") >= 3, res.stderr  # one line per shard
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"] == 9 and summary["streamed"]["shards"] == 3 and summary["stop"] == "agents"
    assert summary["start"]["kind"] == "fitted" and summary["start"]["agents"] == 6  # the toy run's 6 agents
    assert (out / "start.npz").is_file()
    assert json.loads((out / "meta.json").read_text())["streamed"] == {
        "shard_agents": 4,
        "sample": 5,
        "learn_start": True,
    }
    assert summary["streamed"]["start_after_first_shard"]["agents"] == 4  # the first shard's 4 agents
    with np.load(out / "solution.npz", allow_pickle=False) as f:
        assert f["theta"].shape[0] == 5  # the sample
    assert sorted(p.name for p in (out / "agents").iterdir()) == [
        "index.json",
        "shard-00000.npz",
        "shard-00001.npz",
        "shard-00002.npz",
    ]
    res = run_mfcx("reuse", "--resume", str(out), "--no-plots", "--quiet")  # nothing left: the same summary
    assert res.returncode == 0, res.stderr
    again = json.loads((out / "summary.json").read_text())
    assert again["objective_Jr"] == summary["objective_Jr"] and again["start"] == summary["start"]
    bad = run_mfcx("reuse", str(toy_quad_run), "--agents", "9", "--shard-agents", "0", "--out", str(tmp_path / "b"))
    assert bad.returncode == 2 and "--shard-agents" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    for flags in (("--shard-agents", "4", "--checkpoint-seconds", "-1"), ("--checkpoint-seconds", "5")):
        bad = run_mfcx("reuse", str(toy_quad_run), "--agents", "9", *flags, "--out", str(tmp_path / "c"))
        assert bad.returncode == 2 and "--checkpoint-seconds" in bad.stderr, bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "c").exists()


def test_an_unconverged_stream_says_why_in_one_line(capsys, tmp_path):
    """Out of passes in a shard, or stalled shards (``solver.stall``): one line on stderr with the agents left
    above tol, the reason, the setting that changes it and where the shards' own account is."""
    from mfcx._config import SolverConfig
    from mfcx.cli._stream import say_stream_unconverged

    summary = {"streamed": {"unconverged_agents": 180, "shards": 3, "agents_done": 7000}, "stopped": "stalled"}
    say_stream_unconverged(summary, SolverConfig(), tmp_path)
    line = capsys.readouterr().err.strip()
    assert line.startswith("mfcx: not converged: 180 agents of 7000 above tol 0.5 on their own gradient over 3"), line
    assert "stalled: 10 passes in a row" in line and "--set solver.stall=0" in line and "\n" not in line, line
    assert str(tmp_path / "agents" / "index.json") in line, line
    say_stream_unconverged(summary | {"stopped": "max_outer"}, SolverConfig(max_outer=50), tmp_path)
    line = capsys.readouterr().err.strip()
    assert "ran out of its 50 passes" in line and "solver.max_outer=100" in line and "stall" not in line, line
