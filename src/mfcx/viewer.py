"""``mfcx view RUN_DIR``: one self-contained, interactive HTML page of a solved swarm in 3-D.

The page embeds plotly.js (``plotly.offline.get_plotlyjs()``, about 4.8 MB) and its own small script, so it opens
with no network access. It shows the agents' positions at one time step as ONE ``scatter3d`` marker trace,
optional thin trails for an evenly spaced subsample of agents, the obstacle boxes as translucent ``mesh3d`` boxes
and the target as a black X, with play/pause, a time slider and a choice of colour metric (with a colour bar).

Design, for responsiveness at 5,000 agents x 51 time steps:

* The trajectories are embedded ONCE, not as one plotly frame per step: positions ``(steps, 3, N)`` and each
  metric ``(steps, N)`` are quantised to uint16 over their own range (per coordinate for positions; error at most
  range / 131070, e.g. 0.1 mm over 10 m) and base64-encoded in a JSON block. The page decodes them into
  ``Float32Array`` s and, on slider input or while playing, calls ``Plotly.restyle`` on the agent trace with the
  x, y, z and colour arrays of step k. Updates are coalesced: a slider move during a redraw only keeps the latest
  step. ``window.mfcxViewer.lastRedrawMs`` holds the last update's time (restyle plus two animation frames).
* The colour range of a metric is fixed over all steps (its minimum to its 99th percentile) so colours compare
  across time; the axis ranges are fixed too (the box of all positions, the target and the obstacles).
* Metrics, per agent and step: ``distance`` (Euclidean distance of the position to the target's position) and
  ``nn`` (distance to the nearest other agent shown; exact, ``mfcx._metrics.nearest_neighbour_distances``: a
  k-d tree per step, about 0.7 s at 10,000 x 51 on this project's 2-core CPU, where the chunked O(N^2) screen
  before it took 4.7 s).
* Above ``max_agents`` agents an evenly spaced subset is shown (and metrics are computed on that subset).

* The obstacles are those of the problem the run's config builds (its ``Obstacles`` state cost), built with a
  stand-in feature map: no solve, no weights file.

:func:`write_viewer` is a plain function; the output is written atomically (temporary file + rename). In headless
Chromium without a GPU the page renders with software WebGL; ``--enable-unsafe-swiftshader --use-angle=swiftshader``
opts in to it explicitly (see ``tests/test_viewer.py``).
"""

from __future__ import annotations

import base64
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

METRICS: dict[str, str] = {
    "distance": "distance to target",
    "nn": "nearest-neighbour distance",
}
DEFAULT_MAX_AGENTS = 10_000
DEFAULT_TRAILS = 50


def _quantised(a: np.ndarray, axis: int | None = None) -> dict:
    """uint16 over the range of ``a`` (per index of ``axis`` when given): base64 data, offsets and scales."""
    a = np.asarray(a, np.float64)
    if axis is None:
        lo, hi = np.min(a, keepdims=True), np.max(a, keepdims=True)
    else:
        other = tuple(i for i in range(a.ndim) if i != axis)
        lo, hi = np.min(a, axis=other, keepdims=True), np.max(a, axis=other, keepdims=True)
    scale = np.where(hi > lo, (hi - lo) / 65535.0, 1.0)
    q = np.rint((a - lo) / scale).astype("<u2")
    return {
        "b64": base64.b64encode(q.tobytes()).decode("ascii"),
        "lo": [float(x) for x in lo.ravel()],
        "scale": [float(x) for x in scale.ravel()],
    }


def _box_mesh(lower: Sequence[float], upper: Sequence[float], name: str) -> dict:
    (x0, y0, z0), (x1, y1, z1) = lower, upper
    return {
        "type": "mesh3d",
        "name": name,
        "x": [x0, x1, x1, x0, x0, x1, x1, x0],
        "y": [y0, y0, y1, y1, y0, y0, y1, y1],
        "z": [z0, z0, z0, z0, z1, z1, z1, z1],
        "i": [7, 0, 0, 0, 4, 4, 6, 6, 4, 0, 3, 2],
        "j": [3, 4, 1, 2, 5, 6, 5, 2, 0, 1, 6, 3],
        "k": [0, 7, 2, 3, 6, 7, 1, 1, 5, 5, 7, 6],
        "color": "#d62728",
        "opacity": 0.2,
        "flatshading": True,
        "hoverinfo": "name",
        "showlegend": True,
    }


def _obstacle_boxes(cfg) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """The obstacle boxes of the run's problem: its state cost, built as ``build_problem`` builds it."""
    from ._costs import Obstacles
    from ._presets import build_problem

    cost = build_problem(cfg, features=_NoFeatures()).state_cost
    return cost.boxes() if isinstance(cost, Obstacles) else []


def _NoFeatures():  # a tiny stand-in feature map: the viewer needs the problem's costs, not its features
    import jax.numpy as jnp

    from ._features import RandomFourierFeatures

    return RandomFourierFeatures(omega=jnp.zeros((1, 3)), alpha=1.0)


def build_page(
    positions: np.ndarray,
    *,
    target: Sequence[float],
    boxes: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
    T: float = 1.0,
    title: str = "mfcx swarm",
    color: str = "distance",
    trails: int = DEFAULT_TRAILS,
    total_agents: int | None = None,
) -> str:
    """The HTML page for ``positions`` (N, S, 3), ``S`` = time steps + 1, sampled uniformly on [0, T]."""
    if color not in METRICS:
        raise ValueError(f"color: unknown metric {color!r} (expected one of {', '.join(METRICS)})")
    P = np.asarray(positions, np.float64)
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[0] < 1 or P.shape[1] < 1:
        raise ValueError(f"states: expected positions of shape (N, steps, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("states: positions contain NaN or infinity")
    N, S, _ = P.shape
    from ._metrics import distance_to_target, nearest_neighbour_distances

    metrics = {"distance": distance_to_target(P, target), "nn": nearest_neighbour_distances(P)}
    mdata = {}
    for key, vals in metrics.items():
        lo, hi = float(np.min(vals)), float(np.quantile(vals, 0.99))
        mdata[key] = {"label": METRICS[key], "cmin": lo, "cmax": hi if hi > lo else lo + 1.0}
        mdata[key] |= _quantised(vals.T)  # (S, N)
    pos = _quantised(np.transpose(P, (1, 2, 0)), axis=1)  # (S, 3, N), per-coordinate range

    # fixed axis ranges: everything drawn, with a margin
    pts = [P.reshape(-1, 3), np.asarray(target, np.float64)[None, :3]]
    pts += [np.asarray(b, np.float64).reshape(2, 3) for b in boxes]
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * np.maximum(hi - lo, 1e-9).max()
    lo, hi = lo - pad, hi + pad
    span = hi - lo
    ratio = np.maximum(span / span.max(), 0.25)

    nt = min(max(int(trails), 0), N)
    trail = None
    if nt > 0:
        idx = np.unique(np.linspace(0, N - 1, nt).round().astype(int))
        seg = np.concatenate([P[idx], np.full((len(idx), 1, 3), np.nan)], axis=1).reshape(-1, 3)
        trail = {
            "type": "scatter3d",
            "mode": "lines",
            "name": f"trails ({len(idx)} agents)",
            "x": [None if math.isnan(v) else round(v, 4) for v in seg[:, 0]],
            "y": [None if math.isnan(v) else round(v, 4) for v in seg[:, 1]],
            "z": [None if math.isnan(v) else round(v, 4) for v in seg[:, 2]],
            "line": {"color": "rgba(70,70,70,0.5)", "width": 2},
            "hoverinfo": "skip",
            "connectgaps": False,
        }
    static = [_box_mesh(lo_b, hi_b, f"obstacle {i + 1}") for i, (lo_b, hi_b) in enumerate(boxes)]
    # the target as a black X drawn with lines (the four diagonals of a small cube): marker symbols are font
    # glyphs in WebGL and need a font with that glyph, lines do not
    t3 = np.asarray(target, np.float64)[:3]
    arm = 0.03 * float(span.max())
    cross = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        a = np.array([sx, sy, 1.0]) * arm
        cross += [list(t3 - a), list(t3 + a), [None] * 3]
    static.append(
        {
            "type": "scatter3d",
            "mode": "lines",
            "name": "target",
            "x": [c[0] for c in cross],
            "y": [c[1] for c in cross],
            "z": [c[2] for c in cross],
            "line": {"color": "black", "width": 7},
            "connectgaps": False,
            "hovertemplate": f"target ({t3[0]:g}, {t3[1]:g}, {t3[2]:g})<extra></extra>",
        }
    )
    data = {
        "N": N,
        "S": S,
        "T": float(T),
        "title": title,
        "totalAgents": int(total_agents if total_agents is not None else N),
        "metric": color,
        "metrics": mdata,
        "pos": pos,
        "trail": trail,
        "static": static,
        "ranges": [[float(lo[i]), float(hi[i])] for i in range(3)],
        "aspect": [float(r) for r in ratio],
    }
    import plotly.offline

    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    options = "".join(
        f'<option value="{k}"{" selected" if k == color else ""}>{v}</option>' for k, v in METRICS.items()
    )
    esc = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return (
        _PAGE.replace("%TITLE%", esc)
        .replace("%OPTIONS%", options)
        .replace("%LAST%", str(S - 1))
        .replace("%DATA%", blob)
        .replace("%PLOTLYJS%", plotly.offline.get_plotlyjs())
    )


def write_viewer(
    run_dir: str | Path,
    out: str | Path | None = None,
    *,
    color: str = "distance",
    max_agents: int = DEFAULT_MAX_AGENTS,
    trails: int = DEFAULT_TRAILS,
) -> Path:
    """Write the viewer of a run directory (default ``RUN_DIR/viewer.html``); returns the path written.

    Bad input (missing or damaged run directory, unknown metric, bad counts) raises ``ValueError`` naming the field.
    """
    from . import _io
    from ._config import load_toml
    from ._presets import PRESETS
    from ._run_files import load_solution

    if color not in METRICS:
        raise ValueError(f"color: unknown metric {color!r} (expected one of {', '.join(METRICS)})")
    if isinstance(max_agents, bool) or not isinstance(max_agents, int) or max_agents < 1:
        raise ValueError(f"max_agents: expected a positive integer, got {max_agents!r}")
    if isinstance(trails, bool) or not isinstance(trails, int) or trails < 0:
        raise ValueError(f"trails: expected a non-negative integer, got {trails!r}")
    run = Path(run_dir)
    if not run.is_dir():
        raise ValueError(f"run_dir: {run}: no such run directory")
    for name in ("config.toml", "solution.npz"):
        if not (run / name).is_file():
            raise ValueError(f"run_dir: {run}: not a run directory (no {name})")
    cfg = load_toml(run / "config.toml", PRESETS)
    arrays, _ = load_solution(run / "solution.npz")
    states = arrays["states"]
    p = cfg.problem
    if states.shape[1] != p.n + 1 or states.shape[2] != p.state_dim:
        raise ValueError(
            f"{run / 'solution.npz'}: states: shape {states.shape} disagrees with the config "
            f"(n + 1 = {p.n + 1} steps, d = {p.state_dim})"
        )
    total = states.shape[0]
    if total > max_agents:
        states = states[np.unique(np.linspace(0, total - 1, max_agents).round().astype(int))]
    shown = states.shape[0]
    title = (
        f"{cfg.name}: {shown:,} agents" + (f" of {total:,}" if shown < total else "") + f", {p.n} steps, T = {p.T:g}"
    )
    html = build_page(
        states[:, :, :3],
        target=p.target[:3],
        boxes=_obstacle_boxes(cfg),
        T=p.T,
        title=title,
        color=color,
        trails=trails,
        total_agents=total,
    )
    path = Path(out) if out is not None else run / "viewer.html"
    if path.is_dir():
        raise ValueError(f"out: {path} is a directory")
    with _io._atomic(path) as fh:
        os.fchmod(fh.fileno(), 0o644)  # a page to open and share, unlike the run's data files
        fh.write(html.encode("utf-8"))
    return path


_PAGE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<link rel="icon" href="data:,">
<title>%TITLE%</title>
<style>
body { font-family: system-ui, sans-serif; margin: 0; }
#bar { display: flex; gap: 0.8em; align-items: center; padding: 6px 10px; background: #f3f3f3; flex-wrap: wrap; }
#bar h1 { font-size: 1em; margin: 0 1em 0 0; font-weight: 600; }
#step { width: 30em; max-width: 50vw; }
#plot { width: 100vw; height: calc(100vh - 44px); }
</style>
<script type="text/javascript">%PLOTLYJS%</script>
</head>
<body>
<div id="bar">
  <h1>%TITLE%</h1>
  <button id="play" type="button">Play</button>
  <input id="step" type="range" min="0" max="%LAST%" value="0" step="1" aria-label="time step">
  <span id="time"></span>
  <label>colour <select id="metric">%OPTIONS%</select></label>
  <label><input id="trails" type="checkbox" checked> trails</label>
</div>
<div id="plot"></div>
<script type="application/json" id="mfcx-data">%DATA%</script>
<script type="text/javascript">
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("mfcx-data").textContent);
  const N = D.N, S = D.S;
  function decode(q, parts) {  // uint16 base64 -> Float32Array, `parts` blocks with their own lo/scale
    const bin = atob(q.b64), bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const u = new Uint16Array(bytes.buffer), out = new Float32Array(u.length);
    const block = u.length / (S * parts);
    for (let i = 0; i < u.length; i++) {
      const p = Math.floor(i / block) % parts;
      out[i] = q.lo[p] + u[i] * q.scale[p];
    }
    return out;
  }
  const pos = decode(D.pos, 3);  // (S, 3, N)
  const metric = {};
  for (const k in D.metrics) metric[k] = decode(D.metrics[k], 1);  // (S, N)
  const gd = document.getElementById("plot");
  const slider = document.getElementById("step"), playBtn = document.getElementById("play");
  const timeLabel = document.getElementById("time"), select = document.getElementById("metric");
  const trailsBox = document.getElementById("trails");
  const state = { step: 0, metric: D.metric, playing: false, busy: false, pending: null, lastRedrawMs: null, redraws: 0 };
  window.mfcxViewer = state;

  function coords(k, c) { return pos.slice((k * 3 + c) * N, (k * 3 + c + 1) * N); }
  function colours(k) { return metric[state.metric].slice(k * N, (k + 1) * N); }
  function markerStyle() {
    const m = D.metrics[state.metric];
    return { cmin: m.cmin, cmax: m.cmax, colorscale: "Viridis", colorbar: { title: { text: m.label, side: "right" }, len: 0.7, x: 1, xanchor: "right" } };
  }
  function label(k) {
    timeLabel.textContent = "step " + k + " / " + (S - 1) + ",  t = " + (k * D.T / Math.max(S - 1, 1)).toFixed(3);
  }
  const frame = () => new Promise((r) => requestAnimationFrame(() => r()));

  async function update(k, restyleMetric) {
    const t0 = performance.now();
    const upd = { x: [coords(k, 0)], y: [coords(k, 1)], z: [coords(k, 2)], "marker.color": [colours(k)] };
    if (restyleMetric) {
      const m = markerStyle();
      upd["marker.cmin"] = m.cmin; upd["marker.cmax"] = m.cmax; upd["marker.colorbar.title.text"] = m.colorbar.title.text;
    }
    await Plotly.restyle(gd, upd, [0]);
    await frame(); await frame();
    state.lastRedrawMs = performance.now() - t0;
    state.redraws += 1;
  }
  // coalescing: while a redraw runs, only the latest requested step (and metric) is kept
  async function request(k, restyleMetric) {
    state.pending = { k: k, m: restyleMetric || (state.pending && state.pending.m) };
    if (state.busy) return;
    state.busy = true;
    try {
      while (state.pending) {
        const p = state.pending; state.pending = null;
        state.step = p.k; slider.value = p.k; label(p.k);
        await update(p.k, p.m);
      }
    } catch (e) { console.error(e); }
    state.busy = false;
  }
  state.setStep = (k) => request(Math.max(0, Math.min(S - 1, k | 0)), false);
  state.setMetric = (name) => { state.metric = name; select.value = name; return request(state.step, true); };

  async function play() {
    const minFrameMs = 1000 / 20;
    while (state.playing) {
      const t0 = performance.now();
      const k = state.step >= S - 1 ? 0 : state.step + 1;
      await request(k, false);
      const wait = minFrameMs - (performance.now() - t0);
      if (wait > 0) await new Promise((r) => setTimeout(r, wait));
      if (k === S - 1) { state.playing = false; playBtn.textContent = "Play"; }
    }
  }
  playBtn.addEventListener("click", () => {
    state.playing = !state.playing;
    playBtn.textContent = state.playing ? "Pause" : "Play";
    if (state.playing) play();
  });
  slider.addEventListener("input", () => { state.playing = false; playBtn.textContent = "Play"; state.setStep(+slider.value); });
  select.addEventListener("change", () => state.setMetric(select.value));
  trailsBox.addEventListener("change", () => { if (D.trail) Plotly.restyle(gd, { visible: trailsBox.checked }, [1]); });

  const agents = {
    type: "scatter3d", mode: "markers", name: "agents",
    x: coords(0, 0), y: coords(0, 1), z: coords(0, 2),
    marker: Object.assign({ size: N > 2000 ? 2 : 3.5, color: colours(0), opacity: 0.9 }, markerStyle()),
    hovertemplate: "(%{x:.2f}, %{y:.2f}, %{z:.2f})<br>%{marker.color:.3g}<extra>agent</extra>",
  };
  const traces = [agents];
  if (D.trail) traces.push(D.trail);
  for (const t of D.static) traces.push(t);
  const axis = (i, name) => ({ range: D.ranges[i], autorange: false, title: { text: name } });
  const layout = {
    margin: { l: 0, r: 40, t: 0, b: 0 },
    showlegend: true, legend: { x: 0, y: 1 },
    uirevision: "keep",
    scene: {
      xaxis: axis(0, "x"), yaxis: axis(1, "y"), zaxis: axis(2, "z"),
      aspectmode: "manual", aspectratio: { x: D.aspect[0], y: D.aspect[1], z: D.aspect[2] },
    },
  };
  if (!D.trail) trailsBox.disabled = true;
  label(0);
  Plotly.newPlot(gd, traces, layout, { displaylogo: false, responsive: true }).then(async () => {
    await frame(); await frame();
    document.body.dataset.ready = "1";
  }).catch((e) => console.error(e));
})();
</script>
</body>
</html>
"""
