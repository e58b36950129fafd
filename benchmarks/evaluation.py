"""Where one evaluation's time goes: the value and gradient of an agent's cost, batched as the backend runs it.

For the run RUN's problem and prices (a quadrotor run: its features, per-step Nystrom landmarks after a refit),
times ``vmap(value_and_grad(agent cost))`` over ``--agents`` agents in blocks of ``--block`` (``lax.map`` over
the blocks, one CPU device, float32), for each variant of ``--variants``, interleaved over ``--repeats`` rounds:

  full         the agent's cost as mfcx computes it (rollout, private costs, the priced field ``along``)
  private      without the interaction (rollout and private costs)
  rollout      the rollout alone (a stand-in cost of its states, so its transpose runs too)
  diff         the priced field from differences ``x - z`` instead of ``|x|^2 + |z|^2 - 2 x.z`` (one product)
  full-uK      the full cost with the rollout's scan unrolled K times (any K)

Prints and writes (``--out``) the median microseconds per agent of each and its ratio to ``full``, and each
variant's largest value and gradient difference from ``full``.

    python benchmarks/evaluation.py RUN [--agents 1024] [--block 32] [--variants full,private,rollout,diff,full-u5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run directory (mfcx solve quadrotor ...)")
    ap.add_argument("--agents", type=int, default=1024)
    ap.add_argument("--block", type=int, default=32)
    ap.add_argument("--variants", default="full,private,rollout,diff,full-u2,full-u5")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "evaluation.json"))
    args = ap.parse_args()
    if args.agents % args.block:
        raise SystemExit("--agents: expected a multiple of --block")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mfcx import _agent
    from mfcx._pipeline import load_run
    from mfcx._run_files import device_info

    _, problem, a, _ = load_run(args.run)
    x0 = jnp.asarray(problem.initial.sample(args.agents, seed=0), jnp.float32)
    solved = np.load(Path(args.run) / "solution.npz", allow_pickle=False)["theta"]
    theta = jnp.asarray(np.resize(solved, (args.agents, *solved.shape[1:])), jnp.float32)  # the run's controls
    priced = problem.expansion.priced(jnp.asarray(a, jnp.float32))

    def along_diff(xs):  # the same field from differences (landmarks per step or shared)
        z = priced.landmarks
        e = xs[:, None, :] - (z if z.ndim == 3 else z[None])
        return jnp.sum(priced.kernel.profile(jnp.sum(e * e, -1)) * priced.v, axis=-1)

    def rollout(x, th, unroll):
        grid, f = problem.grid, problem.dynamics

        def step(z, tu):
            z_next = grid.step(f, tu[0], z, tu[1])
            return z_next, z_next

        times = (jnp.arange(grid.n) * grid.h).astype(x.dtype)
        return jnp.concatenate([x[None], jax.lax.scan(step, x, (times, th), unroll=unroll)[1]])

    def make(variant: str):
        unroll = int(variant.split("-u")[1]) if "-u" in variant else 1

        def cost(x, th):
            states = rollout(x, th, unroll)
            if variant == "rollout":
                return jnp.sum(states[-1] ** 2) + jnp.sum(th**2)
            private = _agent.private_cost_from_states(problem, states, th)
            if variant == "private":
                return private
            pos = _agent.positions(problem, states[1:])
            field = along_diff(pos) if variant == "diff" else priced.along(pos)
            return private + problem.grid.h * jnp.sum(field)

        per_block = jax.vmap(jax.value_and_grad(cost, argnums=1))
        b = args.block
        return jax.jit(
            lambda x, th: jax.lax.map(
                lambda xt: per_block(*xt), (x.reshape(-1, b, *x.shape[1:]), th.reshape(-1, b, *th.shape[1:]))
            )
        )

    variants = args.variants.split(",")
    if "full" not in variants:
        variants = ["full", *variants]
    fns = {v: make(v) for v in variants}
    outs = {v: fn(x0, theta) for v, fn in fns.items()}
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.repeats):
        for v, fn in fns.items():
            jax.block_until_ready(fn(x0, theta))
            t0 = time.perf_counter()
            for _ in range(5):
                out = fn(x0, theta)
            jax.block_until_ready(out)
            times[v].append((time.perf_counter() - t0) / 5 / args.agents * 1e6)
    ref = statistics.median(times["full"])
    rows = []
    for v in variants:
        value = float(jnp.max(jnp.abs(outs[v][0] - outs["full"][0]) / jnp.abs(outs["full"][0])))
        grad = float(jnp.max(jnp.abs(outs[v][1] - outs["full"][1])) / jnp.max(jnp.abs(outs["full"][1])))
        med = statistics.median(times[v])
        rows.append(
            {
                "variant": v,
                "us_per_agent": med,
                "all_us": times[v],
                "time_ratio_to_full": med / ref,
                "value_rel_diff": value,
                "grad_rel_diff": grad,
            }
        )
        print(f"{v:10s} {med:8.2f} us/agent  x{med / ref:5.2f} of full   value diff {value:.1e}  grad diff {grad:.1e}")
    result = {"device": device_info(), "run": str(args.run), "agents": args.agents, "block": args.block, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
