"""Reuse of a saved ``a`` (paper §V-E) as an outer loop: the prices never move; primal steps only."""

from __future__ import annotations

from typing import ClassVar

from jax import Array

from .._problem import Problem
from ._protocol import Measures, OuterLoop


class Reuse(OuterLoop):
    """The prices stay the given ``a0``: every agent solves its own problem against them, independent of the
    others; the loop stops on the primal criterion alone. A solve with it needs ``a0``."""

    criteria: ClassVar[tuple[str, ...]] = ("primal_grad_norm",)
    needs_prices: ClassVar[bool] = True
    fixed_prices: ClassVar[bool] = True

    def init(self, problem: Problem, a0: Array) -> Array:
        return a0

    def prices(self, state: Array) -> Array:
        return state

    def step(self, problem: Problem, state: Array, measures: Measures) -> Array:
        return state
