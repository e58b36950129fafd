"""Nystrom features: the kernel's own columns at landmarks placed where the agents are.

``zeta(x) = W k(Z, x)`` with landmarks ``Z = z_1 .. z_m`` and ``W = K_ZZ^{-1/2}``, so that

    zeta(x)^T zeta(y) = k(x, Z) K_ZZ^{-1} k(Z, y),

the orthogonal projection of ``K(x, .)`` onto the span of the kernel's columns at the landmarks (Williams &
Seeger 2001). Three properties make it the default expansion (``features.type = "nystrom"``):

* it is exact at the landmarks and accurate between them wherever the landmarks cover the swarm, so its accuracy
  is a matter of placing them, not of fitting a network: they are the k-means centres of positions of the swarm
  (:func:`fit_nystrom`), measured ones after a solve, or a prior cloud before it;
* ``K(x, x) - zeta(x)^T zeta(x) >= 0`` (the power function) is a pointwise certificate: by Cauchy-Schwarz in the
  kernel's Hilbert space ``|K(x, y) - zeta(x)^T zeta(y)| <= sqrt(P(x) P(y))`` (:meth:`NystromFeatures.power`);
* the priced form is a radial-basis network, ``a_k^T zeta(x) = sum_j v_kj K(z_j, x)`` with ``v = a W``: one
  kernel value per landmark and agent step, the cost of the paper's network with as many hidden units.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _validate as v
from ._features import FeatureMap, PricedFeatures, _array_digest
from ._kernels import Kernel, RadialKernel

#: eigenvalues of ``K_ZZ`` below this fraction of the largest are floored there (a landmark set whose columns are
#: nearly dependent keeps a bounded ``W``; it only loses accuracy in those directions)
EIGEN_FLOOR = 1e-10


def kernel_columns(kernel: Kernel, landmarks: Array, x: Array) -> Array:
    """``k(Z, x)``: the kernel between every landmark and the position ``x``, shape (m,)."""
    if isinstance(kernel, RadialKernel):
        d = landmarks - x
        return kernel.profile(jnp.sum(d * d, axis=-1))
    return jax.vmap(kernel, in_axes=(0, None))(landmarks, x)


def kernel_block(kernel: Kernel, landmarks: Array, xs: Array) -> Array:
    """``k(Z, x_j)`` for positions ``xs`` (B, dim): shape (B, m). A radial kernel's squared distances come from one
    matrix product, ``|x|^2 + |z|^2 - 2 x.z`` (clamped at 0 against round-off), as in its tiled pair sums."""
    if isinstance(kernel, RadialKernel):
        d2 = jnp.sum(xs * xs, -1)[:, None] + jnp.sum(landmarks * landmarks, -1)[None, :] - 2.0 * xs @ landmarks.T
        return kernel.profile(jnp.maximum(d2, 0.0))
    return jax.vmap(lambda x: kernel_columns(kernel, landmarks, x))(xs)


def _whitening(gram: np.ndarray) -> np.ndarray:
    """``K_ZZ^{-1/2}`` (symmetric) of a Gram matrix, eigenvalues floored at :data:`EIGEN_FLOOR` of the largest."""
    gram = 0.5 * (gram + gram.T)
    w, u = np.linalg.eigh(gram)
    if not w[-1] > 0:
        raise ValueError("features.landmarks: the kernel's Gram matrix at the landmarks is not positive definite")
    w = np.maximum(w, EIGEN_FLOOR * w[-1])
    return (u / np.sqrt(w)) @ u.T


class NystromFeatures(FeatureMap):
    """``zeta(x) = W k(Z, x)`` (see the module), the exact ``kernel`` at landmarks ``Z``.

    Shared landmarks: ``Z`` (m, dim), ``W`` (r, m). Per-step landmarks (:attr:`stepwise`): ``Z`` (n, m, dim) and
    ``W`` (n, r, m), step ``k`` using ``Z_k`` and ``W_k`` (:meth:`at`): each step's landmarks cover the swarm where
    it is at that step, at the same cost per evaluation (m kernel values), and need no reference path.
    """

    landmarks: Array
    W: Array
    kernel: Kernel

    def __check_init__(self) -> None:
        z, w = self.landmarks, self.W
        nd = getattr(z, "ndim", 0)
        if nd not in (2, 3):
            raise ValueError(
                f"features.landmarks: expected an (m, dim) or (n, m, dim) array, got shape {getattr(z, 'shape', None)}"
            )
        lead = z.shape[:-2]
        if getattr(w, "ndim", 0) != nd or w.shape[:-2] != lead or w.shape[-1] != z.shape[-2]:
            raise ValueError(
                f"features.W: expected an {'(n, ' if lead else '('}r, {z.shape[-2]}) array (one column per "
                f"landmark{', per step' if lead else ''}), got shape {getattr(w, 'shape', None)}"
            )
        if self.kernel.dim != z.shape[-1]:
            raise ValueError(
                f"features.landmarks: expected {self.kernel.dim}-D landmarks (the kernel's dimension), "
                f"got {z.shape[-1]}-D"
            )

    @staticmethod
    def from_landmarks(kernel: Kernel, landmarks: object, *, float32_values: bool = False) -> NystromFeatures:
        """The Nystrom map of ``kernel`` at ``landmarks``, (m, dim) shared or (n, m, dim) per step:
        ``W = K_ZZ^{-1/2}`` of each landmark set (symmetric, computed in float64).

        ``float32_values``: landmarks and ``W`` rounded to float32 values (``W`` from the rounded landmarks), so that
        the map is the same, bit for bit, whatever precision JAX runs in: a problem built in a float64 session has the
        fingerprint of its rebuild in a float32 one (what the pipeline's maps do; the rounding changes the kernel
        values by about 1e-7 relative, far below the expansion's own error)."""
        shape = (None, None, kernel.dim) if np.ndim(landmarks) == 3 else (None, kernel.dim)
        z = np.asarray(v.finite_array("features.landmarks", landmarks, shape), dtype=np.float64)
        if float32_values:
            z = z.astype(np.float32).astype(np.float64)
        if z.shape[-2] < 1:
            raise ValueError("features.landmarks: expected at least one landmark, got none")
        sets = z if z.ndim == 3 else z[None]
        with _x64():
            grams = np.asarray(
                jax.vmap(lambda zz: jax.vmap(lambda p: kernel_columns(kernel, zz, p))(zz))(jnp.asarray(sets)),
                dtype=np.float64,
            )
        W = np.stack([_whitening(g) for g in grams])
        W = W if z.ndim == 3 else W[0]
        if float32_values:
            W = W.astype(np.float32).astype(np.float64)
        dtype = jnp.result_type(float)
        return NystromFeatures(jnp.asarray(z, dtype), jnp.asarray(W, dtype), kernel)

    @property
    def stepwise(self) -> bool:
        """Whether every time step has landmarks of its own."""
        return self.landmarks.ndim == 3

    @property
    def r(self) -> int:
        return int(self.W.shape[-2])

    @property
    def dim(self) -> int:
        return int(self.landmarks.shape[-1])

    @property
    def m(self) -> int:
        """Number of landmarks (kernel values per evaluation)."""
        return int(self.landmarks.shape[-2])

    @property
    def steps(self) -> int | None:
        """The number of time steps the per-step landmarks are for (None: shared landmarks)."""
        return int(self.landmarks.shape[0]) if self.stepwise else None

    def __call__(self, x: Array) -> Array:
        if self.stepwise:
            raise ValueError("features: Nystrom features with per-step landmarks need the time step (use .at(x, k))")
        return self.W @ kernel_columns(self.kernel, self.landmarks, x)

    def at(self, x: Array, k: Array | int) -> Array:
        if not self.stepwise:
            return self(x)
        return self.W[k - 1] @ kernel_columns(self.kernel, self.landmarks[k - 1], x)

    def along(self, xs: Array) -> Array:
        """The kernel's columns of all n steps at once (:meth:`summand_along`), then ``W`` (or each step's ``W_k``)
        as a product over the steps."""
        return self.feature_sum(self.summand_along(xs), 1)

    def summand_along(self, xs: Array) -> Array:
        """The kernel's columns ``k(Z_k, x_k)`` (n, m) of all n steps at once (squared distances from one product
        for a radial kernel, as :func:`kernel_block`): the features before ``W``, which is linear."""
        if not self.stepwise:
            return kernel_block(self.kernel, self.landmarks, xs)
        if isinstance(self.kernel, RadialKernel):
            z = self.landmarks  # step k's position against step k's landmarks: (n, m) squared distances
            d2 = jnp.sum(xs * xs, -1)[:, None] + jnp.sum(z * z, -1) - 2.0 * jnp.einsum("kd,kmd->km", xs, z)
            return self.kernel.profile(jnp.maximum(d2, 0.0))
        return jax.vmap(lambda z, x: kernel_columns(self.kernel, z, x))(self.landmarks, xs)

    def feature_sum(self, total: Array, count: Array | int) -> Array:
        return jnp.einsum("krm,km->kr", self.W, total) if self.stepwise else total @ self.W.T

    @property
    def contracted_kernel(self) -> Kernel:
        """``zeta_k = W_k k(Z_k, .)`` is the kernel's feature map projected on the landmarks' span (a contraction
        where ``W`` floors an eigenvalue), so the kernel's distance bounds the features' (K_r = I)."""
        return self.kernel

    def priced(self, a: Array) -> LandmarkPrices:
        a = jnp.asarray(a)
        v_ = jnp.einsum("kr,krm->km", a, self.W) if self.stepwise else a @ self.W
        return LandmarkPrices(self.landmarks, v_, self.kernel)

    def power(self, x: Array, k: Array | int = 1) -> Array:
        """``P(x) = K(x, x) - zeta(x)^T zeta(x) >= 0`` (up to round-off) at step ``k``: ``|K - K_r| <= sqrt(P(x)
        P(y))`` for the pairs of a step."""
        z = self.at(x, k)
        return self.kernel(x, x) - z @ z

    def describe(self) -> dict:
        return super().describe() | {
            "landmarks": self.m,
            "per_step": self.stepwise,
            "kernel": self.kernel.describe(),
            "weights_sha256": _array_digest(self.landmarks, self.W),
        }


class LandmarkPrices(PricedFeatures):
    """``a_k^T zeta_k(x) = v_k^T k(Z_k, x)`` with ``v_k = a_k W_k`` (n, m): ``W`` is applied once to the prices."""

    landmarks: Array
    v: Array
    kernel: Kernel

    def _landmarks(self, k: Array | int) -> Array:
        return self.landmarks[k - 1] if self.landmarks.ndim == 3 else self.landmarks

    def __call__(self, x: Array, k: Array | int) -> Array:
        return jnp.dot(self.v[k - 1], kernel_columns(self.kernel, self._landmarks(k), x))

    def along(self, xs: Array) -> Array:
        if self.landmarks.ndim == 3 and isinstance(self.kernel, RadialKernel):
            z = self.landmarks  # step k's position against step k's landmarks: (n, m) squared distances
            d2 = jnp.sum(xs * xs, -1)[:, None] + jnp.sum(z * z, -1) - 2.0 * jnp.einsum("kd,kmd->km", xs, z)
            cols = self.kernel.profile(jnp.maximum(d2, 0.0))
        elif self.landmarks.ndim == 3:
            cols = jax.vmap(lambda z, x: kernel_columns(self.kernel, z, x))(self.landmarks, xs)
        else:
            cols = kernel_block(self.kernel, self.landmarks, xs)
        return jnp.sum(cols * self.v, axis=-1)

    def derivatives(self, x: Array, k: Array | int) -> tuple[Array, Array]:
        """For a radial kernel ``phi(|x - z|^2)``, in closed form with ``e_j = x - z_j``:
        ``grad = sum_j v_j 2 phi'_j e_j`` and ``hess = sum_j v_j (4 phi''_j e_j e_j^T + 2 phi'_j I)`` (phi' and phi''
        by forward differentiation of the profile, elementwise): one pass over the landmarks instead of the
        ``dim`` passes of a Hessian by automatic differentiation."""
        if not isinstance(self.kernel, RadialKernel):
            return super().derivatives(x, k)
        e = x - self._landmarks(k)  # (m, dim)
        d2 = jnp.sum(e * e, axis=-1)
        ones = jnp.ones_like(d2)
        dphi, ddphi = jax.jvp(lambda t: jax.jvp(self.kernel.profile, (t,), (ones,))[1], (d2,), (ones,))
        w1 = 2.0 * self.v[k - 1] * dphi
        w2 = 4.0 * self.v[k - 1] * ddphi
        grad = w1 @ e
        hess = (e * w2[:, None]).T @ e + jnp.sum(w1) * jnp.eye(x.shape[0], dtype=x.dtype)
        return grad, hess


def kmeanspp_start(points: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """The k-means++ start (Arthur & Vassilvitskii 2007) of ``m`` centres among ``points`` (M, dim): SciPy's
    ``kmeans2(minit="++")`` seeding, the same draws from ``rng`` and the same centres, with each point's squared
    distance to its nearest centre kept from one centre to the next (M distances per centre) instead of recomputed
    to all the centres so far (M i at centre i): 2 s of the 4.4 s of quad-1k's refit (50 steps of 4,000 points and
    100 landmarks) was SciPy's seeding, 0.75 s of this function's before its distances were summed by column."""
    cols = np.ascontiguousarray(points.T)  # (dim, M): each coordinate's M values contiguous
    start = np.empty((m, points.shape[1]))
    start[0] = points[rng.integers(points.shape[0])]
    nearest = None
    for i in range(1, m):
        # the squared distance summed coordinate by coordinate, as np.sum over a row adds them (the same bits),
        # on whole columns: a sum over each row of (M, 3) was 3x slower (a reduction call per point)
        new = (cols[0] - start[i - 1, 0]) ** 2
        for d in range(1, cols.shape[0]):
            new += (cols[d] - start[i - 1, d]) ** 2
        nearest = new if nearest is None else np.minimum(nearest, new, out=nearest)
        start[i] = points[int(np.searchsorted((nearest / nearest.sum()).cumsum(), rng.uniform()))]
    return start


def kmeans_landmarks(points: object, m: int, seed: int = 0) -> np.ndarray:
    """``m`` landmarks: the k-means centres of ``points`` (M, dim) (the k-means++ start, :func:`kmeanspp_start`,
    then SciPy's 30 Lloyd iterations: ``kmeans2(points, m, iter=30, minit="++")``'s centres).

    Clusters that end empty are dropped, so fewer than ``m`` may come back when the points have fewer distinct
    values than ``m``.
    """
    pts = np.asarray(v.finite_array("points", points, (None, None)), dtype=np.float64)
    m = v.positive_int("features.r", m)
    if pts.shape[0] < m:
        raise ValueError(
            f"features.r: expected at most {pts.shape[0]} landmarks (the points to place them on), got {m}"
        )
    return _lloyd(pts, kmeanspp_start(pts, m, np.random.default_rng(seed)), 30)


def _lloyd(points: np.ndarray, start: np.ndarray, iterations: int) -> np.ndarray:
    """SciPy's ``kmeans2`` Lloyd iterations from the centres ``start``; the centres whose cluster ended empty are
    dropped."""
    from scipy.cluster.vq import kmeans2

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SciPy warns about an empty cluster; those are dropped
        centres, labels = kmeans2(points, start, iter=iterations, minit="matrix")
    return centres[np.unique(labels)]


def fit_nystrom(
    kernel: Kernel, points: object, r: int, seed: int = 0, *, float32_values: bool = False
) -> NystromFeatures:
    """Nystrom features of ``kernel`` with ``r`` landmarks at the k-means centres of ``points`` (M, dim)
    (``float32_values``: see :meth:`NystromFeatures.from_landmarks`)."""
    return NystromFeatures.from_landmarks(kernel, kmeans_landmarks(points, r, seed), float32_values=float32_values)


def fit_nystrom_steps(
    kernel: Kernel,
    positions: object,
    r: int,
    seed: int = 0,
    *,
    window: int = 2,
    spread: float = 0.5,
    copies: int = 3,
    max_points: int = 4000,
    follow: int = 0,
    float32_values: bool = False,
) -> NystromFeatures:
    """Nystrom features with per-step landmarks: at every step ``k``, ``r`` landmarks at the k-means centres of the
    positions ``positions`` ((N, n, dim)) of steps ``k - window .. k + window``, each also with ``copies`` copies
    moved by ``spread`` kernel widths at random (at most ``max_points`` of them, a fixed random subsample).

    Every step's centres are :func:`kmeans_landmarks`' (k-means++ and 30 Lloyd iterations). With ``follow`` > 0,
    every step after the first starts from the step before's centres instead and takes ``follow`` Lloyd iterations
    (SciPy's ``kmeans2`` from that start): the neighbouring steps' clouds share most of their points. A step where
    a followed cluster ends empty (the swarm moved away from a centre, typical of a few agents and many landmarks)
    gets its own k-means++ start and 30 iterations: refilled with points of the cloud at random, the landmarks of
    20 quadrotors left their solves unconverged (4 seeds of 4). Measured with ``follow = 10``: quad-1k's refit (50
    steps of 4,000 points, 100 landmarks) 2-3x faster and as accurate along the solution, but 50-agent solves took
    50 % more dual updates, so the default is 0.

    The neighbouring steps and the moved copies make the landmarks cover the neighbourhood of the swarm, not only
    the points it occupied: an optimiser that moves the agents a little finds no hole in the expansion there (with
    landmarks exactly at the agents' positions, the interaction between them is exact and falls away from them:
    measured at 20 quadrotors, the continued solve then moved the agents where the error was 82 %).
    ``float32_values``: see :meth:`NystromFeatures.from_landmarks`.
    """
    pos = np.asarray(v.finite_array("positions", positions, (None, None, kernel.dim)), dtype=np.float64)
    r = v.positive_int("features.r", r)
    follow = v.positive_int("follow", follow, 0)
    _, n_steps, dim = pos.shape
    width = kernel.length_scale
    rng = np.random.default_rng(seed)
    clouds = []
    for k in range(n_steps):
        pts = pos[:, max(0, k - window) : k + window + 1].reshape(-1, dim)
        pts = np.concatenate([pts] + [pts + spread * width * rng.standard_normal(pts.shape) for _ in range(copies)])
        if pts.shape[0] > max_points:
            pts = pts[rng.choice(pts.shape[0], max_points, replace=False)]
        clouds.append(pts)
    m = min(r, min(c.shape[0] for c in clouds))
    sets = []
    for k, pts in enumerate(clouds):
        z = _lloyd(pts, sets[-1], follow) if k > 0 and follow > 0 else None
        if z is None or z.shape[0] < m:  # a followed cluster ended empty: the step's own k-means++ start instead
            z = kmeans_landmarks(pts, m, seed + k)
        if z.shape[0] < m:  # clusters ended empty (repeated positions): points of the cloud make up the number
            z = np.concatenate([z, pts[rng.choice(pts.shape[0], m - z.shape[0], replace=False)]])
        sets.append(z)
    return NystromFeatures.from_landmarks(kernel, np.stack(sets), float32_values=float32_values)


def _x64():
    """A context in which JAX computes in float64 (``jax.enable_x64`` since 0.7; ``jax.experimental`` before)."""
    ctx = getattr(jax, "enable_x64", None)
    if ctx is None:  # pragma: no cover - older JAX
        from jax.experimental import enable_x64 as ctx
    return ctx(True)
