"""XLA's FLOP count of a jitted program, with every loop's body counted as many times as the loop runs.

XLA's cost analysis (``compiled.cost_analysis()["flops"]``) counts the body of a while loop ONCE, whatever its
trip count: the compiled ``lax.scan`` of 50 matrix products reports the FLOPs of one. Each ``scan`` of the
program's jaxpr (``fori_loop`` with static bounds is one) is therefore compiled on its own and its count added
``length - 1`` more times, recursively for nested loops::

    total(program) = xla(program) + extra(program)
    extra(jaxpr)   = sum over its scans s of  length_s * (xla(body_s) + extra(body_s)) - xla(body_s)

A ``while_loop`` (a trip count known only at run time) is counted once, as XLA does, and reported, so that a
caller can say the count is a lower bound. The body compiled alone may fuse a little differently than inside the
program; the counts are XLA's own either way (used by ``benchmarks/roofline.py``; tested in tests/test_flops.py
against the same products written without a loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
from jax.extend import core as jcore


@dataclass(frozen=True)
class Count:
    flops: float  # with every scan's body times its length
    xla_flops: float  # XLA's own count of the whole program (each loop body once)
    while_loops: int  # loops of unknown trip count in the program, each counted once


def _xla_flops(compiled) -> float:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0)) if cost else 0.0


def _closed_flops(closed: jcore.ClosedJaxpr) -> float:
    """XLA's count of a closed jaxpr compiled as a program of its own."""
    args = [jax.ShapeDtypeStruct(v.shape, v.dtype) for v in closed.in_avals]
    return _xla_flops(jax.jit(jcore.jaxpr_as_fun(closed)).lower(*args).compile())


def _sub_jaxprs(params: dict):
    for value in params.values():
        for item in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(item, jcore.ClosedJaxpr):
                yield item
            elif isinstance(item, jcore.Jaxpr):
                yield jcore.ClosedJaxpr(item, ())


def _extra(jaxpr: jcore.Jaxpr) -> tuple[float, int]:
    """The FLOPs XLA's count leaves out of ``jaxpr``'s loops, and how many while loops it holds."""
    extra, whiles = 0.0, 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "scan":
            body = eqn.params["jaxpr"]
            once = _closed_flops(body)
            inner, w = _extra(body.jaxpr)
            extra += eqn.params["length"] * (once + inner) - once
            whiles += w
            continue
        if name == "while":
            whiles += 1
        for sub in _sub_jaxprs(eqn.params):
            inner, w = _extra(sub.jaxpr)
            extra += inner
            whiles += w
    return extra, whiles


def count(fn, *args) -> tuple[Count, object]:
    """The FLOP count of ``jax.jit(fn)`` at ``args``, and the compiled program (to time)."""
    compiled = jax.jit(fn).lower(*args).compile()
    xla = _xla_flops(compiled)
    extra, whiles = _extra(jax.make_jaxpr(fn)(*args).jaxpr)
    return Count(flops=xla + extra, xla_flops=xla, while_loops=whiles), compiled
