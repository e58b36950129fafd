"""Figures from arrays (matplotlib, headless); :mod:`mfcx.report` draws them from a run directory.

Every function takes numpy arrays (or plain lists of dicts) and returns a :class:`matplotlib.figure.Figure`;
:func:`save` / :func:`save_all` write it atomically (temporary name in the same folder, then rename) as PNG,
SVG or PDF, chosen by the file suffix. Numerics never import this module; it may import numerics.

Large swarms: :func:`trajectories` draws at most ``MAX_TRAJECTORIES`` agents, a fixed random subsample
(``numpy.random.default_rng(0)``, sorted indices) beyond that, and says so in the figure title
("300 of 5000 agents drawn"). The heavy artists (lines, point clouds) are rasterised inside SVG/PDF files
so that vector files stay small; axes and text stay vector.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

MAX_TRAJECTORIES = 1000
DPI = 110
FORMATS = ("png", "svg", "pdf")
_CRITERIA = (
    ("primal_grad_norm", "primal ‖∇θ L‖"),
    ("dual_residual", "dual max‖a − K_r c‖"),
    ("mfc_grad_norm", "MFC ‖∇θ J_r‖"),
)


def _subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    """At most ``limit`` agent indices: all of them, or a fixed random subsample (seed 0, sorted) beyond that."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def subsample_note(drawn: int, total: int) -> str:
    """The title suffix that documents a subsample ("" when every agent is drawn)."""
    return f" ({drawn} of {total} agents drawn, fixed random subsample)" if drawn < total else ""


def _box_faces(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [v[i] for i in idx]


def draw_boxes_3d(ax, boxes, alpha: float = 0.15) -> None:
    """Translucent obstacle boxes ``[(lower, upper), ...]`` on a 3-D axis."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    for lo, hi in boxes:
        ax.add_collection3d(
            Poly3DCollection(_box_faces(lo, hi), alpha=alpha, facecolor="gray", edgecolor="k", linewidths=0.3)
        )


def _equalish_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3 + 0.15 * (hi - lo).max()))


def trajectories(
    states: np.ndarray, target=None, boxes=(), *, max_agents: int = MAX_TRAJECTORIES, title: str = ""
) -> Figure:
    """3-D trajectories of the swarm with a side (x-z) and a top (x-y) view (paper Fig. 1, 5).

    Every drawn agent is a thin line; the start cloud (green) and final positions (red) are marked, the
    target is a black X and obstacle boxes ``[(lower, upper), ...]`` are drawn translucent. ``states`` is
    (N, n+1, d) with the position in the first 3 components. Beyond ``max_agents`` agents a fixed random
    subsample is drawn and the title says how many (see :func:`subsample_note`).
    """
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    states = np.asarray(states)
    idx = _subsample(states.shape[0], max_agents)
    pos = states[idx, :, :3]
    lw = 0.3 if len(idx) > 200 else 0.6
    fig = plt.figure(figsize=(13, 4.5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.add_collection3d(Line3DCollection(list(pos), lw=lw, alpha=0.4, color="tab:blue", rasterized=True))
    ax.scatter(*pos[:, 0].T, s=2, color="tab:green", label="start", rasterized=True)
    ax.scatter(*pos[:, -1].T, s=2, color="tab:red", label="final", rasterized=True)
    extent = [pos.reshape(-1, 3)]
    if target is not None:
        ax.scatter([target[0]], [target[1]], [target[2]], marker="x", s=80, color="black", label="target")
        extent.append(np.asarray(target[:3], dtype=float)[None])
    draw_boxes_3d(ax, boxes)
    for lo, hi in boxes:
        extent.append(np.array([lo, hi], dtype=float))
    allpts = np.concatenate(extent)
    pad = 0.05 * (allpts.max(axis=0) - allpts.min(axis=0)) + 1e-3
    ax.set_xlim(allpts[:, 0].min() - pad[0], allpts[:, 0].max() + pad[0])
    ax.set_ylim(allpts[:, 1].min() - pad[1], allpts[:, 1].max() + pad[1])
    ax.set_zlim(allpts[:, 2].min() - pad[2], allpts[:, 2].max() + pad[2])
    _equalish_3d(ax, allpts)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(loc="upper left", fontsize=7)
    for k, (i, j, name) in enumerate(((0, 2, "side view (x-z)"), (0, 1, "top view (x-y)"))):
        a2 = fig.add_subplot(1, 3, k + 2)
        a2.add_collection(LineCollection(list(pos[:, :, [i, j]]), lw=lw, alpha=0.4, color="tab:blue", rasterized=True))
        a2.scatter(pos[:, 0, i], pos[:, 0, j], s=2, color="tab:green", rasterized=True)
        a2.scatter(pos[:, -1, i], pos[:, -1, j], s=2, color="tab:red", rasterized=True)
        for lo, hi in boxes:
            a2.add_patch(plt.Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], alpha=0.2, color="gray"))
        if target is not None:
            a2.plot(target[i], target[j], "kx", ms=10, mew=2)
        a2.autoscale_view()
        a2.set_xlabel("xyz"[i])
        a2.set_ylabel("xyz"[j])
        a2.set_title(name)
        a2.set_aspect("equal", adjustable="datalim")
    fig.suptitle((title or "trajectories") + subsample_note(len(idx), states.shape[0]))
    fig.tight_layout()
    return fig


def _column(history: Sequence[Mapping], key: str) -> np.ndarray:
    out = []
    for h in history:
        v = h.get(key)
        try:
            out.append(float(v) if v not in (None, "") else np.nan)
        except (TypeError, ValueError):
            out.append(np.nan)
    return np.asarray(out, dtype=float)


def _has(history: Sequence[Mapping], key: str) -> bool:
    return bool(history) and key in history[0]


def criteria(history: Sequence[Mapping], tol: float = 0.5, *, title: str = "") -> Figure:
    """Stopping criteria against outer iteration (left) and cumulative wall time (right), ε as a dashed line.

    A primal-dual history has the primal, dual and MFC norms (paper Fig. 5); a coupled history has
    ``grad_norm`` (the gradient of the coupled objective), drawn instead. Rows are dicts, numbers or strings
    (as read from ``history.csv``).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    it = _column(history, "iteration")
    t = _column(history, "wall_time_s")
    series = [(k, name) for k, name in _CRITERIA if _has(history, k)]
    if _has(history, "grad_norm"):
        series.append(("grad_norm", "coupled ‖∇θ J‖"))
    for ax, x, label in ((axes[0], it, "outer iteration"), (axes[1], t, "cumulative wall time (s)")):
        for key, name in series:
            y = _column(history, key)
            # a reuse measures its MFC criterion in its last iteration only: a marker where points are few
            ax.semilogy(x, np.where(y > 0, y, np.nan), marker="." if np.isfinite(y).sum() < 30 else None, label=name)
        ax.axhline(tol, color="k", ls="--", lw=0.8, label=f"ε = {tol:g}")
        ax.set_xlabel(label)
        ax.set_ylabel("criterion")
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or "stopping criteria")
    fig.tight_layout()
    return fig


def gradient_vs_time(curves: Mapping[str, Sequence[Mapping]], tol: float = 0.5, *, title: str = "") -> Figure:
    """Gradient norm of J_r against cumulative run time, several methods on one axis (paper Fig. 7).

    A primal-dual history contributes its ``mfc_grad_norm``, a coupled one its ``grad_norm``.
    """
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, hist in curves.items():
        key = "mfc_grad_norm" if _has(hist, "mfc_grad_norm") else "grad_norm"
        y = _column(hist, key)
        ax.semilogy(_column(hist, "wall_time_s"), np.where(y > 0, y, np.nan), label=name)
    ax.axhline(tol, color="k", ls="--", lw=0.8, label=f"ε = {tol:g}")
    ax.set_xlabel("cumulative run time (s)")
    ax.set_ylabel("‖∇θ J_r‖")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def kernel_slice(
    kernel,
    expansion,
    lower=None,
    upper=None,
    *,
    z: float | None = None,
    points: int = 120,
    center=None,
    half_width: float = 3.0,
    step: int | None = None,
    title: str = "",
) -> Figure:
    """K(x, m), K_r(x, m) and K_r − K on the plane through m parallel to x-y (paper Fig. 4).

    Either a box ``lower``/``upper`` (m = its middle, or its x-y middle at height ``z``) or ``center`` = m with
    the square ``m ± half_width``. ``step`` (1..n) evaluates a centred expansion at that time step, whose
    features are ``ζ(x − m_step)``.
    """
    import jax
    import jax.numpy as jnp

    if center is not None:
        mid = np.asarray(center, dtype=float)
        lo, hi = mid - half_width, mid + half_width
    else:
        lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        mid = (lo + hi) / 2 if z is None else np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z])
    xs = np.linspace(lo[0], hi[0], points)
    ys = np.linspace(lo[1], hi[1], points)
    X, Y = np.meshgrid(xs, ys)
    pts = jnp.asarray(np.stack([X.ravel(), Y.ravel(), np.full(X.size, mid[2])], axis=1))
    y0 = jnp.asarray(mid)
    K = np.asarray(jax.vmap(lambda p: kernel(p, y0))(pts)).reshape(X.shape)
    Kr = np.asarray(jax.vmap(lambda p: expansion.kernel(p, y0, step))(pts)).reshape(X.shape)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    vmax = float(max(np.abs(K).max(), np.abs(Kr).max()))
    dmax = float(np.abs(Kr - K).max()) or 1.0
    for ax, data, name in ((axes[0], K, "K"), (axes[1], Kr, "K_r"), (axes[2], Kr - K, "K_r − K")):
        diff = name == "K_r − K"
        im = ax.pcolormesh(
            X,
            Y,
            data,
            shading="auto",
            cmap="RdBu_r" if diff else "viridis",
            vmin=-dmax if diff else min(0.0, float(Kr.min())),
            vmax=dmax if diff else vmax,
            rasterized=True,
        )
        fig.colorbar(im, ax=ax)
        ax.set_title(f"{name}(x, m)")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_aspect("equal")
    where = f"m = ({mid[0]:.2g}, {mid[1]:.2g}, {mid[2]:.2g}), slice z = {mid[2]:.2g}"
    rel = float(np.linalg.norm(Kr - K) / max(np.linalg.norm(K), 1e-300))
    fig.suptitle(
        f"{title + ': ' if title else ''}{where}{f', step {step}' if step else ''}, relative L2 difference {rel:.3g}"
    )
    fig.tight_layout()
    return fig


def timing(rows: Sequence[Mapping], *, title: str = "") -> Figure:
    """Interaction evaluation time against N, exact vs expansion, log-log (paper Fig. 2)."""
    fig, ax = plt.subplots(figsize=(5.5, 4))
    n = [r["N"] for r in rows]
    ax.loglog(n, [r["exact_s"] for r in rows], "o-", label="exact O(N²)")
    ax.loglog(n, [r["expanded_s"] for r in rows], "s-", label="expansion O(N r)")
    ax.set_xlabel("N agents")
    ax.set_ylabel("time per evaluation (s), value + gradient")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def reuse_summary(
    sizes: Sequence[int], rel_traj, rel_a, *, paper: Sequence[float] | None = (0.0302, 0.0301, 0.0304)
) -> Figure:
    """Relative trajectory and coefficient differences against the number of agents used to estimate a (Fig. 8).

    ``rel_traj``/``rel_a``: one value per size, or one row per seed (then the mean with the seeds' spread as error
    bars, and each seed faintly). ``paper``: the paper's trajectory differences for the sizes but the last."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, values, label in (
        (axes[0], rel_traj, "‖z(a_N) − z(a_ref)‖ / ‖z(a_ref)‖"),
        (axes[1], rel_a, "‖a_N − a_ref‖ / ‖a_ref‖"),
    ):
        runs = np.atleast_2d(np.asarray(values, dtype=float))
        for row in runs if len(runs) > 1 else ():
            ax.plot(sizes, row, "-", color="tab:blue", alpha=0.25, lw=0.8)
        ax.errorbar(
            sizes,
            runs.mean(0),
            yerr=runs.std(0) if len(runs) > 1 else None,
            fmt="o-",
            color="tab:blue",
            capsize=3,
            label=f"mfcx ({len(runs)} seed{'s' if len(runs) > 1 else ''})",
        )
        ax.set_xlabel("agents N used to estimate a")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    if paper is not None and len(paper) == len(sizes) - 1:
        axes[0].plot(sizes[:-1], paper, "s--", color="tab:gray", label="paper")
    axes[0].legend()
    fig.suptitle(f"reuse: differences against the reference N = {sizes[-1]}")
    fig.tight_layout()
    return fig


def reuse_trajectories(
    trajs: Mapping[int, np.ndarray], target=None, *, max_agents: int = 300, view: tuple[int, int] = (0, 2)
) -> Figure:
    """The same fresh agents solved with each a* (one side-view panel per estimate size; paper Fig. 6).

    ``trajs`` maps the number of agents used to estimate a to the (N, n+1, d) states; at most ``max_agents``
    agents are drawn (the same fixed random subsample in every panel, said in the title).
    """
    sizes = list(trajs)
    i, j = view
    fig, axes = plt.subplots(1, len(sizes), figsize=(3.5 * len(sizes) + 0.5, 3.6), squeeze=False, sharey=True)
    total = next(iter(trajs.values())).shape[0]
    idx = _subsample(total, max_agents)
    for ax, n in zip(axes[0], sizes, strict=True):
        pos = np.asarray(trajs[n])[idx][:, :, [i, j]]
        ax.add_collection(LineCollection(list(pos), lw=0.4, alpha=0.5, color="tab:blue", rasterized=True))
        ax.scatter(pos[:, -1, 0], pos[:, -1, 1], s=2, color="tab:red", rasterized=True)
        if target is not None:
            ax.plot(target[i], target[j], "kx", ms=9, mew=2)
        ax.autoscale()
        ax.set_title(f"a* from N = {n}")
        ax.set_xlabel("xyz"[i])
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("xyz"[j])
    fig.suptitle("reuse: fresh agents, primal only with each a*" + subsample_note(len(idx), total))
    fig.tight_layout()
    return fig


def dual_heatmap(a: np.ndarray, *, T: float = 1.0, title: str = "") -> Figure:
    """The dual coefficients a (n time steps × r features) as a heat map, time t_k = k T / n downwards."""
    a = np.asarray(a)
    n, r = a.shape
    fig, ax = plt.subplots(figsize=(7, 4.5))
    vmax = float(np.abs(a).max()) or 1.0
    im = ax.imshow(
        a,
        aspect="auto",
        cmap="RdBu_r",
        vmin=-vmax,
        vmax=vmax,
        extent=(0.5, r + 0.5, T * (n + 0.5) / n, T * 0.5 / n),
        interpolation="nearest",
    )
    fig.colorbar(im, ax=ax, label="a_k,j")
    ax.set_xlabel("feature j")
    ax.set_ylabel("time t_k")
    ax.set_title(title or f"dual coefficients a ({n} steps × {r} features)")
    fig.tight_layout()
    return fig


def target_distances(states: np.ndarray, target) -> np.ndarray:
    """Distance of every agent's position to the target's at every step: (N, n+1, d) -> (N, n+1)."""
    from ._metrics import distance_to_target

    return distance_to_target(np.asarray(states)[:, :, :3], target)


def distances(
    times: np.ndarray,
    min_pair: np.ndarray | None,
    target_dist: np.ndarray | None,
    *,
    pair_times: np.ndarray | None = None,
    title: str = "",
    pair_note: str = "",
) -> Figure:
    """Minimum pairwise distance (left) and distance to the target (right) over time.

    ``min_pair`` is (len(pair_times),) — e.g. :func:`mfcx._metrics.min_pair_distances` or the run summary's
    ``min_pair_distance_per_step`` (steps 1..n); ``target_dist`` is (N, len(times)) from
    :func:`target_distances`, drawn as its mean, median, the 5–95 % band and the maximum.
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    if min_pair is not None and len(min_pair):
        pt = times[-len(min_pair) :] if pair_times is None else pair_times
        ax.plot(pt, min_pair, ".-", color="tab:purple")
        ax.set_ylim(bottom=0)
    else:
        ax.text(0.5, 0.5, "fewer than 2 agents", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time t")
    ax.set_ylabel("min ‖x_i − x_j‖, i ≠ j")
    ax.set_title("minimum pairwise distance" + pair_note)
    ax.grid(True, alpha=0.3)
    ax = axes[1]
    if target_dist is not None:
        d = np.asarray(target_dist)
        lo, med, hi = np.percentile(d, [5, 50, 95], axis=0)
        ax.fill_between(times, lo, hi, alpha=0.25, color="tab:blue", label="5–95 %")
        ax.plot(times, d.mean(axis=0), color="tab:blue", label="mean")
        ax.plot(times, med, color="tab:blue", ls=":", label="median")
        ax.plot(times, d.max(axis=0), color="tab:red", lw=0.8, label="max")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    ax.set_xlabel("time t")
    ax.set_ylabel("‖x_i − x_target‖")
    ax.set_title("distance to target")
    ax.grid(True, alpha=0.3)
    fig.suptitle(title or "distances over time")
    fig.tight_layout()
    return fig


def save(fig: Figure, path: str | Path, *, dpi: int = DPI, close: bool = True) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) atomically: a temporary name, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format=fmt, dpi=dpi)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        if close:
            plt.close(fig)
    return path


def save_all(fig: Figure, directory: str | Path, stem: str, formats: Sequence[str] = ("png", "svg")) -> list[Path]:
    """Write ``fig`` as ``directory/stem.FORMAT`` for each format (png, svg, pdf), then close it."""
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise ValueError(f"formats: expected some of {', '.join(FORMATS)}, got {', '.join(bad)}")
    try:
        return [save(fig, Path(directory) / f"{stem}.{fmt}", close=False) for fmt in formats]
    finally:
        plt.close(fig)
