"""Hermite (Mercer) features: the Gaussian kernel's own eigenfunctions for a Gaussian measure on the swarm.

For the 1-D Gaussian kernel ``exp(-(x - y)^2 / (2 sigma^2))`` and the Gaussian measure of mean ``c`` and standard
deviation ``s``, Mercer's theorem has a closed form (Zhu, Williams, Rohwer and Morciniec 1998; Rasmussen & Williams,
*Gaussian Processes for Machine Learning*, 4.3.1; written as in Fasshauer & McCourt 2012, "Stable evaluation of
Gaussian radial basis function interpolants"). With ``u = x - c``, ``eps^2 = 1 / (2 sigma^2)``,
``alpha^2 = 1 / (2 s^2)``, ``beta = (1 + (2 eps / alpha)^2)^(1/4)`` and ``delta^2 = alpha^2 (beta^2 - 1) / 2``:

    K(x, y) = sum_n lambda_n phi_n(x) phi_n(y),
    lambda_n = sqrt(alpha^2 / (alpha^2 + delta^2 + eps^2)) q^n,   q = eps^2 / (alpha^2 + delta^2 + eps^2) < 1,
    phi_n(x) = sqrt(beta / (2^n n!)) exp(-delta^2 u^2) H_n(alpha beta u)   (H_n: the physicists' Hermite polynomials),

orthonormal in L2 of the measure. The kernel in ``dim`` dimensions is the product of 1-D kernels, so its
eigenfunctions are products over the axes, with one measure width per axis, and the eigenvalue of a multi-index
``(n_1, .., n_dim)`` is the product of the axes' ``lambda``. Keeping the ``r`` largest is the best rank-``r``
expansion in that measure's mean square (Mercer truncation), with no fit: ``features.type = "hermite"``.

* The features are ``zeta_j(x) = sqrt(alpha_K) prod_d sqrt(lambda_{n_jd}) phi_{n_jd}(x_d)`` with ``K_r = I``; each
  term of ``sum_j zeta_j(x)^2`` is positive and the whole series is ``K(x, x)``, so the truncation only ever lies
  below the kernel on the diagonal, and ``K(x, x) - ||zeta(x)||^2 >= 0`` is a pointwise bound like Nystrom's power
  function (:meth:`HermiteFeatures.power`).
* How fast the series converges is set by ``q``: a measure a kernel width wide (``s = sigma``) has ``q = 0.38`` per
  axis and 100 terms carry 98 % of the trace in 3-D; two widths, ``q = 0.61`` and 78 %. So it is accurate where the
  swarm is compact and loses its far pairs first; per-step measures (:func:`fit_hermite_steps`) follow the swarm.
* Evaluated by the stable three-term recurrence of ``exp(-delta^2 u^2) H_n(t) / sqrt(2^n n!)``, which starts from the
  damped value: far from the measure it underflows to 0 (as the kernel does), never to inf * 0.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _validate as v
from ._features import FeatureMap, PricedFeatures, _array_digest
from ._kernels import GaussianKernel, Kernel

#: the largest 1-D degree a fit considers on any axis (the r largest products need more only along an axis whose
#: measure is many kernel widths wide, q close to 1; there the kept set is the largest products below this degree)
MAX_DEGREE = 40
#: a measure width is floored at this fraction of the kernel's (a swarm collapsed onto a point along an axis)
MIN_SCALE = 1e-3


def _require_gaussian(kernel: Kernel) -> None:
    if not isinstance(kernel, GaussianKernel):
        raise ValueError(
            f"features.type: Hermite features are the Gaussian kernel's eigenfunctions, got {type(kernel).__name__}"
        )


def mercer_rates(kernel: GaussianKernel, scale: object) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, ``lambda_0`` and the ratio ``q`` of the 1-D eigenvalues ``lambda_n = lambda_0 q^n`` of the
    normalised kernel for measures of standard deviations ``scale`` (dim,) (NumPy, float64)."""
    s = np.asarray(scale, dtype=np.float64)
    eps2 = 1.0 / (2.0 * kernel.sigma**2)
    a2 = 1.0 / (2.0 * s**2)
    beta2 = np.sqrt(1.0 + 4.0 * eps2 / a2)
    delta2 = 0.5 * a2 * (beta2 - 1.0)
    den = a2 + delta2 + eps2
    return np.sqrt(a2 / den), eps2 / den


def mercer_indices(q: object, r: int) -> np.ndarray:
    """The ``r`` multi-indices (r, dim) with the largest eigenvalues ``prod_d q_d^{n_d}``, largest first; ties go to
    the lexicographically smaller index (deterministic)."""
    q = np.asarray(q, dtype=np.float64)
    r = v.positive_int("features.r", r)
    cap = min(r, MAX_DEGREE)
    grid = np.indices((cap,) * q.shape[0]).reshape(q.shape[0], -1).T
    if grid.shape[0] < r:
        raise ValueError(f"features.r: at most {grid.shape[0]} Hermite features in {q.shape[0]}-D, got {r}")
    score = grid @ -np.log(q)
    order = np.lexsort((*grid.T[::-1], np.round(score, 12)))
    return grid[order[:r]]


def _measure_of(points: np.ndarray, spread: float, width: float, float32_values: bool) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian measure of a cloud (M, dim): its mean and ``spread`` times its per-axis standard deviation
    (``float32_values``: both rounded to float32 values, so that the map is the same, bit for bit, whatever precision
    JAX runs in, as :meth:`mfcx.NystromFeatures.from_landmarks`)."""
    c, s = points.mean(axis=0), np.maximum(spread * points.std(axis=0), MIN_SCALE * width)
    if float32_values:
        c, s = (a.astype(np.float32).astype(np.float64) for a in (c, s))
    return c, s


class HermiteFeatures(FeatureMap):
    """The Gaussian ``kernel``'s Mercer eigenfunctions for a Gaussian measure (see the module).

    Shared (one measure for every step): ``centre`` (dim,), ``scale`` (dim,), ``index`` (r, dim). Per step
    (:attr:`stepwise`): ``centre`` (n, dim), ``scale`` (n, dim), ``index`` (n, r, dim), step ``k`` using row ``k - 1``.
    ``scale`` is the measure's standard deviation per axis; ``index`` the multi-indices kept.
    """

    centre: Array
    scale: Array
    index: Array
    kernel: GaussianKernel
    degree: int = eqx.field(static=True)  # 1 + the largest 1-D degree in ``index``

    def __init__(self, centre: object, scale: object, index: object, kernel: Kernel):
        _require_gaussian(kernel)
        idx = np.asarray(index)
        if idx.ndim not in (2, 3) or idx.shape[-1] != kernel.dim:
            raise ValueError(
                f"features.index: expected an (r, {kernel.dim}) or (n, r, {kernel.dim}) array of degrees, "
                f"got shape {idx.shape}"
            )
        if idx.size and (idx.dtype.kind not in "iu" or idx.min() < 0):
            raise ValueError("features.index: expected non-negative integer degrees")
        lead = idx.shape[:-2]
        shape = (*([None] * len(lead)), kernel.dim)
        c = v.finite_array("features.centre", centre, shape)
        s = v.finite_array("features.scale", scale, shape)
        if c.shape[:-1] != lead or s.shape[:-1] != lead:
            raise ValueError(
                f"features.centre, features.scale: expected shape {(*lead, kernel.dim)} (as features.index's "
                f"leading axes), got {c.shape} and {s.shape}"
            )
        if not np.all(s > 0):
            raise ValueError("features.scale: expected positive measure widths")
        dtype = jnp.result_type(float)
        self.centre = jnp.asarray(c, dtype)
        self.scale = jnp.asarray(s, dtype)
        self.index = jnp.asarray(idx, jnp.int32)
        self.kernel = kernel
        self.degree = int(idx.max()) + 1 if idx.size else 1

    @property
    def stepwise(self) -> bool:
        """Whether every time step has a measure (and multi-indices) of its own."""
        return self.index.ndim == 3

    @property
    def r(self) -> int:
        return int(self.index.shape[-2])

    @property
    def dim(self) -> int:
        return int(self.index.shape[-1])

    @property
    def steps(self) -> int | None:
        """The number of time steps the per-step measures are for (None: one shared measure)."""
        return int(self.index.shape[0]) if self.stepwise else None

    def _step(self, k: Array | int | None) -> tuple[Array, Array, Array]:
        """The measure (centre, scale) and multi-indices of step ``k`` (None or a shared map: the only ones)."""
        if k is None or not self.stepwise:
            return self.centre, self.scale, self.index
        return self.centre[k - 1], self.scale[k - 1], self.index[k - 1]

    def _features(self, x: Array, centre: Array, scale: Array, index: Array) -> Array:
        phi = axis_tables(jnp.asarray(x), centre, scale, self.kernel.sigma, self.degree)  # (degree, dim)
        # feature j's factor on axis d, phi[index[j, d], d], as a one-hot product (a gather's derivative is a
        # scatter; with gathers, the features' mean and the plain priced field cost 5-11x the network's)
        pick = (index[..., None] == jnp.arange(self.degree)).astype(phi.dtype)  # (r, dim, degree)
        cols = jnp.einsum("jdn,nd->jd", pick, phi)
        return np.sqrt(self.kernel.alpha) * jnp.prod(cols, axis=-1)

    def priced(self, a: Array) -> HermitePrices:
        """The field ``a_k^T zeta_k(x)`` with ``a`` folded into a dense coefficient tensor over the axes' degrees
        per step, (n, degree, .., degree): evaluating it contracts the axes' tables one by one (degree^dim
        products, 512 for r = 100 in 3-D) instead of forming the r features."""
        a = jnp.asarray(a)
        n = a.shape[0]
        index = jnp.broadcast_to(self.index, (n, *self.index.shape[-2:]))
        steps = jnp.broadcast_to(jnp.arange(n)[:, None], index.shape[:2])
        coef = jnp.zeros((n, *([self.degree] * self.dim)), a.dtype)
        coef = coef.at[(steps, *jnp.moveaxis(index, -1, 0))].add(np.sqrt(self.kernel.alpha) * a)
        return HermitePrices(self.centre, self.scale, coef, self.kernel.sigma)

    def __call__(self, x: Array) -> Array:
        if self.stepwise:
            raise ValueError("features: Hermite features with per-step measures need the time step (use .at(x, k))")
        return self._features(x, self.centre, self.scale, self.index)

    def at(self, x: Array, k: Array | int) -> Array:
        if not self.stepwise:
            return self(x)
        return self._features(x, *self._step(k))

    @property
    def contracted_kernel(self) -> Kernel:
        """The features are some coordinates of the kernel's Mercer feature map, so ``||zeta_k(x) - zeta_k(y)||^2``
        is part of the series ``K(x, x) - 2 K(x, y) + K(y, y)``: the kernel's distance bounds theirs (K_r = I)."""
        return self.kernel

    def power(self, x: Array, k: Array | int = 1) -> Array:
        """``K(x, x) - ||zeta_k(x)||^2 >= 0``: the eigenvalues left out at ``x`` (a sum of positive terms), so
        ``|K(x, y) - zeta_k(x)^T zeta_k(y)| <= sqrt(P(x) P(y))`` (Cauchy-Schwarz on the left-out terms)."""
        z = self.at(x, k)
        return self.kernel(x, x) - z @ z

    def describe(self) -> dict:
        return super().describe() | {
            "per_step": self.stepwise,
            "kernel": self.kernel.describe(),
            "weights_sha256": _array_digest(self.centre, self.scale, self.index),
        }


def axis_tables(x: Array, centre: Array, scale: Array, sigma: float, degree: int, order: int = 0) -> Array:
    """``sqrt(lambda_n) phi_n(x_d)`` for n < ``degree`` on every axis d: shape (degree, dim), the 1-D factors of
    every feature (see the module; ``scale`` the measure's standard deviations, ``sigma`` the kernel's width).
    ``order`` 1 or 2: also their first (and second) derivatives in ``x_d``, stacked first: (1 + order, degree, dim)."""
    dt = x.dtype
    eps2 = 1.0 / (2.0 * sigma**2)
    a2 = 1.0 / (2.0 * scale.astype(dt) ** 2)
    beta2 = jnp.sqrt(1.0 + 4.0 * eps2 / a2)
    delta2 = 0.5 * a2 * (beta2 - 1.0)
    den = a2 + delta2 + eps2
    u = x - centre.astype(dt)
    c = jnp.sqrt(a2 * beta2)
    t = c * u
    # g_n = exp(-delta^2 u^2) H_n(t) / sqrt(2^n n!), by its three-term recurrence (per axis)
    g = [jnp.exp(-delta2 * u * u)]
    if degree > 1:
        g.append(np.sqrt(2.0) * t * g[0])
    for n in range(1, degree - 1):
        g.append(np.sqrt(2.0 / (n + 1)) * t * g[n] - np.sqrt(n / (n + 1)) * g[n - 1])
    tables = [g]
    # d/du of exp(-delta^2 u^2) h_n(c u), with h_n' = sqrt(2n) h_{n-1}: g_n' = -2 delta^2 u g_n + c sqrt(2n) g_{n-1}
    for _ in range(order):
        prev = tables[-1]
        lower = tables[-2] if len(tables) > 1 else None
        nxt = []
        for n in range(degree):
            term = -2.0 * delta2 * u * prev[n] + (c * np.sqrt(2.0 * n) * prev[n - 1] if n else 0.0)
            if lower is not None:  # the derivative of -2 delta^2 u: once more, -2 delta^2 g_n
                term = term - 2.0 * delta2 * lower[n]
            nxt.append(term)
        tables.append(nxt)
    n = jnp.arange(degree, dtype=dt)[:, None]
    weight = jnp.sqrt(jnp.sqrt(a2 / den) * jnp.sqrt(beta2)) * (eps2 / den) ** (0.5 * n)
    out = jnp.stack([weight * jnp.stack(tab) for tab in tables])
    return out if order else out[0]


def _contract(coef: Array, columns: list[Array]) -> Array:
    """``coef`` (degree, .., degree) contracted with one column (degree,) per axis, first axis first."""
    out = coef
    for col in columns:
        out = jnp.tensordot(col, out, axes=1)
    return out


class HermitePrices(PricedFeatures):
    """``a_k^T zeta_k(x)`` of Hermite features: the coefficient tensor ``coef_k`` (degree, .., degree) contracted
    with the axes' tables of ``x`` (:func:`axis_tables`), shared or per-step measures (``centre``, ``scale``)."""

    centre: Array
    scale: Array
    coef: Array
    sigma: float = eqx.field(static=True)

    def _tables(self, x: Array, k: Array | int, order: int) -> Array:
        stepwise = self.centre.ndim == 2
        centre = self.centre[k - 1] if stepwise else self.centre
        scale = self.scale[k - 1] if stepwise else self.scale
        return axis_tables(x, centre, scale, self.sigma, self.coef.shape[1], order)

    def __call__(self, x: Array, k: Array | int) -> Array:
        x = jnp.asarray(x)
        phi = self._tables(x, k, 0)
        return _contract(self.coef[k - 1].astype(x.dtype), [phi[:, d] for d in range(x.shape[0])])

    def derivatives(self, x: Array, k: Array | int) -> tuple[Array, Array]:
        """In closed form: the field is a product over the axes, so ``d/dx_d`` swaps axis d's table for its
        derivative's (the second derivative's on the Hessian's diagonal, two first derivatives off it)."""
        x = jnp.asarray(x)
        dim = x.shape[0]
        tabs = self._tables(x, k, 2)  # (3, degree, dim): values, first and second derivatives
        coef = self.coef[k - 1].astype(x.dtype)

        def term(orders: dict[int, int]) -> Array:
            return _contract(coef, [tabs[orders.get(d, 0), :, d] for d in range(dim)])

        grad = jnp.stack([term({d: 1}) for d in range(dim)])
        # the Hessian is symmetric: each off-diagonal contraction once, mirrored
        upper = {(d, e): term({d: 2} if d == e else {d: 1, e: 1}) for d in range(dim) for e in range(d, dim)}
        hess = jnp.stack([jnp.stack([upper[min(d, e), max(d, e)] for e in range(dim)]) for d in range(dim)])
        return grad, hess


def fit_hermite(
    kernel: Kernel, points: object, r: int, *, spread: float = 1.0, float32_values: bool = False
) -> HermiteFeatures:
    """Hermite features of ``kernel`` for the Gaussian measure of ``points`` (M, dim): their mean and ``spread``
    times their per-axis standard deviation; the ``r`` multi-indices of largest eigenvalue (``float32_values``: see
    :func:`_measure_of`)."""
    _require_gaussian(kernel)
    pts = np.asarray(v.finite_array("points", points, (None, kernel.dim)), dtype=np.float64)
    v.positive("features.spread", spread)
    c, s = _measure_of(pts, spread, kernel.sigma, float32_values)
    _, q = mercer_rates(kernel, s)
    return HermiteFeatures(c, s, mercer_indices(q, r), kernel)


def fit_hermite_steps(
    kernel: Kernel, positions: object, r: int, *, window: int = 2, spread: float = 1.0, float32_values: bool = False
) -> HermiteFeatures:
    """Hermite features with a measure per step: at step ``k`` the mean and ``spread`` times the per-axis standard
    deviation of the positions ``positions`` ((N, n, dim)) of steps ``k - window .. k + window``, and that
    measure's ``r`` multi-indices of largest eigenvalue."""
    _require_gaussian(kernel)
    pos = np.asarray(v.finite_array("positions", positions, (None, None, kernel.dim)), dtype=np.float64)
    v.positive("features.spread", spread)
    cs, ss, idx = [], [], []
    for k in range(pos.shape[1]):
        cloud = pos[:, max(0, k - window) : k + window + 1].reshape(-1, kernel.dim)
        c, s = _measure_of(cloud, spread, kernel.sigma, float32_values)
        _, q = mercer_rates(kernel, s)
        cs.append(c)
        ss.append(s)
        idx.append(mercer_indices(q, r))
    return HermiteFeatures(np.stack(cs), np.stack(ss), np.stack(idx), kernel)
