"""Figures from arrays or run directories (matplotlib, headless). Numerics never import this module."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

MAX_TRAJECTORIES = 1000


def _subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    """At most ``limit`` agent indices (a fixed random subsample beyond that, so figures stay readable)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def _box_faces(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [v[i] for i in idx]


def trajectories(
    states: np.ndarray, target=None, boxes=(), *, max_agents: int = MAX_TRAJECTORIES, title: str = ""
) -> Figure:
    """3-D trajectories (start cloud, final positions, target X, translucent obstacle boxes) and two views."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    idx = _subsample(states.shape[0], max_agents)
    pos = states[idx, :, :3]
    fig = plt.figure(figsize=(13, 4.5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    for p in pos:
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.3, alpha=0.4, color="tab:blue")
    ax.scatter(*pos[:, 0].T, s=2, color="tab:green", label="start")
    ax.scatter(*pos[:, -1].T, s=2, color="tab:red", label="final")
    if target is not None:
        ax.scatter([target[0]], [target[1]], [target[2]], marker="x", s=80, color="black", label="target")
    for lo, hi in boxes:
        ax.add_collection3d(
            Poly3DCollection(_box_faces(lo, hi), alpha=0.15, facecolor="gray", edgecolor="k", linewidths=0.3)
        )
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(loc="upper left", fontsize=7)
    for k, (i, j, name) in enumerate(((0, 2, "side (x-z)"), (0, 1, "top (x-y)"))):
        a2 = fig.add_subplot(1, 3, k + 2)
        for p in pos:
            a2.plot(p[:, i], p[:, j], lw=0.3, alpha=0.4, color="tab:blue")
        for lo, hi in boxes:
            a2.add_patch(plt.Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], alpha=0.2, color="gray"))
        if target is not None:
            a2.plot(target[i], target[j], "kx", ms=10)
        a2.set_title(name)
        a2.set_aspect("equal", adjustable="datalim")
    note = f" ({len(idx)} of {states.shape[0]} agents drawn)" if len(idx) < states.shape[0] else ""
    fig.suptitle(title + note)
    fig.tight_layout()
    return fig


def criteria(history: list[dict], tol: float = 0.5, *, title: str = "") -> Figure:
    """Primal, dual and MFC criteria against outer iteration and against wall time, with the tolerance."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    it = [h["iteration"] for h in history]
    t = [h["wall_time_s"] for h in history]
    for ax, x, label in ((axes[0], it, "outer iteration"), (axes[1], t, "wall time (s)")):
        for key, name in (("primal_grad_norm", "primal"), ("dual_residual", "dual"), ("mfc_grad_norm", "MFC")):
            if history and key in history[0]:
                ax.semilogy(x, [h[key] for h in history], label=name)
        ax.axhline(tol, color="k", ls="--", lw=0.8, label=f"tol {tol}")
        ax.set_xlabel(label)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def gradient_vs_time(curves: dict[str, list[dict]], tol: float = 0.5, *, title: str = "") -> Figure:
    """Gradient norm of J_r against cumulative run time for several methods (paper Fig. 7)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, hist in curves.items():
        key = "mfc_grad_norm" if hist and "mfc_grad_norm" in hist[0] else "grad_norm"
        ax.semilogy([h["wall_time_s"] for h in hist], [h[key] for h in hist], label=name)
    ax.axhline(tol, color="k", ls="--", lw=0.8)
    ax.set_xlabel("cumulative run time (s)")
    ax.set_ylabel("gradient norm")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def kernel_slice(kernel, expansion, lower, upper, *, z: float | None = None, points: int = 120) -> Figure:
    """K, K_r and their difference on the slice y = 0 of K(x, 0) - as in paper Fig. 4, centred at the box middle."""
    import jax
    import jax.numpy as jnp

    lo, hi = np.asarray(lower), np.asarray(upper)
    mid = (lo + hi) / 2 if z is None else np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z])
    xs = np.linspace(lo[0], hi[0], points)
    ys = np.linspace(lo[1], hi[1], points)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, mid[2])], axis=1)
    y0 = jnp.asarray(mid)
    K = np.asarray(jax.vmap(lambda p: kernel(p, y0))(jnp.asarray(pts))).reshape(X.shape)
    Kr = np.asarray(jax.vmap(lambda p: expansion.kernel(p, y0))(jnp.asarray(pts))).reshape(X.shape)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, data, name in ((axes[0], K, "K"), (axes[1], Kr, "K_r"), (axes[2], Kr - K, "K_r - K")):
        im = ax.pcolormesh(X, Y, data, shading="auto", cmap="viridis" if name != "K_r - K" else "RdBu_r")
        fig.colorbar(im, ax=ax)
        ax.set_title(f"{name}(x, m), m = ({mid[0]:.2g}, {mid[1]:.2g}, {mid[2]:.2g}), z = {mid[2]:.2g}")
        ax.set_aspect("equal")
    fig.tight_layout()
    return fig


def timing(rows: list[dict]) -> Figure:
    """Interaction evaluation time against N, exact vs expansion (paper Fig. 2)."""
    fig, ax = plt.subplots(figsize=(5.5, 4))
    n = [r["N"] for r in rows]
    ax.loglog(n, [r["exact_s"] for r in rows], "o-", label="exact O(N^2)")
    ax.loglog(n, [r["expanded_s"] for r in rows], "s-", label="expansion O(N r)")
    ax.set_xlabel("N agents")
    ax.set_ylabel("time per evaluation (s), value + gradient")
    ax.legend()
    fig.tight_layout()
    return fig


def reuse_summary(sizes: list[int], rel_traj: list[float], rel_a: list[float]) -> Figure:
    """Relative trajectory and coefficient differences against the number of agents used to estimate a."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].plot(sizes, rel_traj, "o-")
    axes[0].set_xlabel("agents used to estimate a")
    axes[0].set_ylabel("||z_a(N) - z_a(ref)|| / ||z_a(ref)||")
    axes[1].plot(sizes, rel_a, "o-")
    axes[1].set_xlabel("agents used to estimate a")
    axes[1].set_ylabel("||a_N - a_ref|| / ||a_ref||")
    fig.tight_layout()
    return fig


def save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
