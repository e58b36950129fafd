"""``mfcx view``: the page's content, its metrics, refusals, and the page itself in headless Chromium.

The browser tests drive Debian's chromium through Selenium and its chromedriver (``bash scripts/install-browser.sh``
installs both); without them they FAIL, unless ``MFCX_SKIP_BROWSER=1`` (then they skip). WebGL runs in software
(SwiftShader): ``--enable-unsafe-swiftshader --use-angle=swiftshader`` opts in to it explicitly, which also keeps
Chromium's "automatic fallback to software WebGL is deprecated" warning out of the console.
"""

import base64
import io
import json
import os
import re
import shutil
import time
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import test_commands
from helpers import mfcx
from mfcx import _metrics, viewer

cli = test_commands.cli  # mfcx.cli.main in-process (fixture)

CHROME_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-default-apps",
    "--disable-sync",
    "--disable-extensions",
    "--no-first-run",
    "--window-size=1000,750",
]


def page_data(html: str) -> dict:
    m = re.search(r'<script type="application/json" id="mfcx-data">(.*?)</script>', html, re.S)
    assert m, "no embedded data block"
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def quad_run(tmp_path_factory, toy_quad_run) -> Path:
    out = tmp_path_factory.mktemp("runs") / "quad"
    shutil.copytree(toy_quad_run, out)  # the page is written into the run directory
    return out


@pytest.fixture(scope="module")
def quad_page(quad_run) -> Path:
    res = mfcx("view", str(quad_run))
    assert res.returncode == 0, res.stderr
    path = quad_run / "viewer.html"
    assert str(path) in res.stdout
    return path


def synthetic_run(root: Path, N: int, n: int = 50) -> Path:
    """A run directory with a quadrotor config and made-up trajectories (no solve): N agents, n + 1 steps."""
    from mfcx import _presets, _run_files

    cfg = _presets.preset("quadrotor")
    cfg = replace(cfg, problem=replace(cfg.problem, n=n, agents=N))
    run = root / f"synthetic-{N}"
    run.mkdir()
    (run / "config.toml").write_text(cfg.to_toml())
    rng = np.random.default_rng(0)
    s = np.linspace(0, 1, n + 1)[None, :, None]
    start = rng.normal(size=(N, 1, 3)) * 0.9 + np.array([0.0, -0.5, 0.0])
    end = np.array([0.0, 0.0, 7.0]) + 0.3 * rng.normal(size=(N, 1, 3))
    pos = start * (1 - s) + end * s + 0.5 * np.sin(np.pi * s) * rng.normal(size=(N, 1, 3))
    states = np.concatenate([pos, np.zeros((N, n + 1, 9))], axis=2)
    fake = types.SimpleNamespace(fingerprint=lambda: "0" * 64)
    _run_files.save_solution(run / "solution.npz", fake, states[:, 0], np.zeros((N, n, 4)), states, np.zeros((n, 2)))
    return run


# ---- page content and metrics (no browser) ----


def test_page_is_self_contained_and_has_the_metrics(quad_page):
    html = quad_page.read_text()
    assert not re.search(r"<script[^>]*\bsrc\s*=", html, re.I), "external script"
    assert not re.search(r"<link[^>]*\bhref\s*=\s*[\"']?(https?:)?//", html, re.I), "external stylesheet"
    assert "plotly.js v" in html  # the library itself is inline
    data = page_data(html)
    assert (data["N"], data["S"], data["totalAgents"]) == (6, 9, 6)
    assert set(data["metrics"]) == {"distance", "nn"}
    assert "distance to target" in html and "nearest-neighbour distance" in html
    assert [t["name"] for t in data["static"]] == ["target"]  # the quadrotor preset has no obstacles
    assert oct(quad_page.stat().st_mode & 0o777) == "0o644"
    assert not list(quad_page.parent.glob(".viewer.html.*"))  # no temporary file left behind


def decode(q: dict, S: int, parts: int, N: int) -> np.ndarray:
    """An embedded uint16 block back to numbers, as the page decodes it: (S, parts, N)."""
    u = np.frombuffer(base64.b64decode(q["b64"]), "<u2").astype(float).reshape(S, parts, N)
    return np.asarray(q["lo"])[None, :, None] + u * np.asarray(q["scale"])[None, :, None]


def quantisation_bound(values: np.ndarray, axis=None) -> np.ndarray:
    """README: "uint16, quantisation error <= range / 131070" (half a step of range / 65535), per coordinate
    for positions; 1e-12 covers the float64 rounding of decoding (measured: the worst error is 0.995 of it)."""
    return np.ptp(values, axis=axis) / 131070 + 1e-12


def test_embedded_positions_and_metrics_decode_to_the_solution(quad_run, quad_page):
    from scipy.spatial import cKDTree

    from mfcx._run_files import load_solution

    states = load_solution(quad_run / "solution.npz")[0]["states"]
    data = page_data(quad_page.read_text())
    N, S = data["N"], data["S"]
    P = states[:, :, :3]

    pos = decode(data["pos"], S, 3, N).transpose(2, 0, 1)  # (N, S, 3)
    err = np.abs(pos - P).max(axis=(0, 1))
    bound = quantisation_bound(P, axis=(0, 1))
    assert np.all(err <= bound), (err, bound)
    # 54 values a coordinate: were they stored finer than uint16, the worst error would not come near the bound
    assert np.all(err > 0.5 * (bound - 1e-12)), (err, bound)
    dist = np.linalg.norm(P - np.array([0.0, 0.0, 7.0]), axis=-1)
    nn = np.stack([cKDTree(P[:, s]).query(P[:, s], k=2)[0][:, 1] for s in range(S)], axis=1)
    for key, ref in (("distance", dist), ("nn", nn)):
        got = decode(data["metrics"][key], S, 1, N)[:, 0, :].T
        assert np.abs(got - ref).max() <= quantisation_bound(ref), key


def test_nearest_neighbour_distance_is_exact():
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(1)
    X = rng.normal(size=(700, 3)) * 2
    # a spread-out step, a tightly clustered one far from the origin, one full of exact ties, one with a duplicate
    dup = X.copy()
    dup[7] = dup[300]
    P = np.stack([X, X * 1e-3 + 50.0, np.round(X, 1), dup], axis=1)
    got = _metrics.nearest_neighbour_distances(P)  # what the viewer colours by
    for s in range(P.shape[1]):
        d = cdist(P[:, s], P[:, s])  # every pair (the implementation uses a k-d tree)
        np.fill_diagonal(d, np.inf)
        np.testing.assert_allclose(got[:, s], d.min(axis=1), rtol=1e-12, atol=1e-12)
    assert got[7, 3] == 0.0 and got[300, 3] == 0.0
    assert np.all(_metrics.nearest_neighbour_distances(P[:1]) == 0)


def test_obstacles_are_the_problems():
    from mfcx import _presets

    boxes = viewer._obstacle_boxes(_presets.preset("double-integrator"))
    assert boxes == [((-2.0, -0.5, 0.0), (2.0, 0.5, 7.0)), ((2.0, -1.0, 0.0), (4.0, 1.0, 4.0))]
    assert viewer._obstacle_boxes(_presets.preset("quadrotor")) == []
    html = viewer.build_page(np.array([np.zeros((3, 3)), np.ones((3, 3))]), target=(0, 0, 7), boxes=boxes)
    assert [t["type"] for t in page_data(html)["static"]] == ["mesh3d", "mesh3d", "scatter3d"]


def test_more_agents_than_max_agents_shows_a_subset(tmp_path):
    run = synthetic_run(tmp_path, N=300, n=5)
    path = viewer.write_viewer(run, tmp_path / "v.html", max_agents=100, trails=0, color="nn")
    data = page_data(path.read_text())
    assert (data["N"], data["totalAgents"], data["metric"], data["trail"]) == (100, 300, "nn", None)
    assert "100 agents of 300" in data["title"]


def test_view_command_out_trails_color_and_max_agents(tmp_path, toy_quad_run, cli):
    """``mfcx view RUN --out FILE --trails 2 --color nn --max-agents 4`` (in-process): the page goes to FILE,
    shows 4 evenly spaced agents of 6 with their nearest-neighbour distances and the trails of 2 of them."""
    from scipy.spatial import cKDTree

    from mfcx._run_files import load_solution

    run = tmp_path / "run"
    shutil.copytree(toy_quad_run, run, ignore=shutil.ignore_patterns("viewer.html"))
    out = tmp_path / "swarm.html"
    argv = ["view", str(run), "--out", str(out), "--trails", "2", "--color", "nn", "--max-agents", "4"]
    rc, lines, _ = cli(*argv)
    assert rc == 0 and [line.split() for line in lines] == [["viewer", str(out)]]
    assert out.is_file() and not (run / "viewer.html").exists()
    data = page_data(out.read_text())
    N, S = data["N"], data["S"]
    assert (N, S, data["totalAgents"], data["metric"]) == (4, 9, 6, "nn")  # the toy run: 6 agents, 8 steps
    assert "4 agents of 6" in data["title"]
    states = load_solution(run / "solution.npz")[0]["states"][:, :, :3]
    P = states[[0, 2, 3, 5]]  # 4 evenly spaced of 6: round(linspace(0, 5, 4))
    pos = decode(data["pos"], S, 3, N).transpose(2, 0, 1)
    assert np.all(np.abs(pos - P).max(axis=(0, 1)) <= quantisation_bound(P, axis=(0, 1)))
    nn = np.stack([cKDTree(P[:, s]).query(P[:, s], k=2)[0][:, 1] for s in range(S)], axis=1)  # among those shown
    assert np.abs(decode(data["metrics"]["nn"], S, 1, N)[:, 0, :].T - nn).max() <= quantisation_bound(nn)

    trail = data["trail"]
    assert trail["name"] == "trails (2 agents)"
    for c, axis in enumerate("xyz"):  # agents 0 and 5 (round(linspace(0, 3, 2)) of those shown), None between
        xs = np.array([np.nan if v is None else v for v in trail[axis]]).reshape(2, S + 1)
        assert np.isnan(xs[:, S]).all()
        np.testing.assert_allclose(xs[:, :S], P[[0, 3], :, c], rtol=0, atol=5e-5 + 1e-12)  # rounded to 4 digits

    assert cli("view", str(run), "--out", str(tmp_path / "bare.html"), "--trails", "0")[0] == 0
    bare = page_data((tmp_path / "bare.html").read_text())
    assert bare["trail"] is None and bare["metric"] == "distance" and bare["N"] == 6


def test_refusals(tmp_path, quad_run):
    def refused(res, *fragments):
        assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
        for f in fragments:
            assert f in lines[0], lines[0]

    refused(mfcx("view", str(tmp_path / "missing")), "run_dir", "no such run directory")
    refused(mfcx("view", str(tmp_path)), "run_dir", "not a run directory")
    refused(mfcx("view", str(quad_run), "--color", "speed"), "color", "speed")
    with pytest.raises(ValueError, match="max_agents"):
        viewer.write_viewer(quad_run, tmp_path / "v.html", max_agents=0)
    with pytest.raises(ValueError, match="out"):
        viewer.write_viewer(quad_run, tmp_path)


# ---- in headless Chromium ----


def start_browser():
    """Headless Chromium driven by Selenium (also used by benchmarks/viewer.py); fails (or skips) without it."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        chromium = None
    if not (chromium and driver):
        msg = "headless Chromium + chromedriver + selenium are needed: run `bash scripts/install-browser.sh` and `pip install -e '.[test]'`"
        if os.environ.get("MFCX_SKIP_BROWSER") == "1":
            pytest.skip(msg + " (skipped: MFCX_SKIP_BROWSER=1)")
        pytest.fail(msg + " (or set MFCX_SKIP_BROWSER=1 to skip)")
    os.environ.setdefault("SE_OFFLINE", "true")  # no Selenium Manager look-ups: the driver is given
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in CHROME_FLAGS:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(driver), options=opts)
    drv.set_script_timeout(60)
    return drv


@pytest.fixture(scope="module")
def browser():
    drv = start_browser()
    yield drv
    drv.quit()


def open_page(drv, path: Path) -> float:
    from selenium.webdriver.support.ui import WebDriverWait

    drv.get_log("browser")  # drop earlier pages' entries
    t0 = time.perf_counter()
    drv.get(path.resolve().as_uri())
    WebDriverWait(drv, 120).until(lambda d: d.execute_script("return document.body.dataset.ready === '1'"))
    return time.perf_counter() - t0


def severe(drv) -> list[dict]:
    return [e for e in drv.get_log("browser") if e["level"] == "SEVERE"]


def canvas_image(drv) -> np.ndarray:
    """A screenshot of the WebGL canvas only (its on-screen rectangle), as an RGB array."""
    from PIL import Image

    png = Image.open(io.BytesIO(drv.get_screenshot_as_png())).convert("RGB")
    r = drv.execute_script(
        "const c = document.querySelector('#plot .gl-container canvas') || document.querySelector('#plot canvas');"
        "const b = c.getBoundingClientRect(); return [b.left, b.top, b.right, b.bottom, window.devicePixelRatio];"
    )
    k = r[4]
    return np.asarray(png.crop(tuple(round(v * k) for v in r[:4])))


def redraw_to(drv, step: int) -> float:
    """Move the slider to ``step`` as a user does (value + input event); the in-page redraw time in ms."""
    return drv.execute_async_script(
        """const done = arguments[1], V = window.mfcxViewer, s = document.getElementById('step');
        const before = V.redraws;
        s.value = String(arguments[0]); s.dispatchEvent(new Event('input', {bubbles: true}));
        (function wait() { if (V.redraws > before && !V.busy) done(V.lastRedrawMs); else setTimeout(wait, 10); })();""",
        step,
    )


def agent_trace(drv) -> dict[str, np.ndarray]:
    """The agent trace as plotly holds it: x, y, z and the marker colours."""
    got = drv.execute_script(
        "const t = document.getElementById('plot')._fullData[0];"
        "return [t.x, t.y, t.z, t.marker.color].map((a) => Array.from(a));"
    )
    return dict(zip("xyzc", (np.asarray(v, dtype=float) for v in got), strict=True))


def check_trace(trace: dict, P: np.ndarray, k: int) -> None:
    """The trace shows step k of positions P (N, S, 3), coloured by the distance to the target: each value within
    the quantisation bound plus the page's float32 rounding (2^-24 relative)."""
    f32 = 2.0**-24
    for c, axis in enumerate("xyz"):
        bound = quantisation_bound(P[:, :, c]) + f32 * np.abs(P[:, :, c]).max()
        assert np.abs(trace[axis] - P[:, k, c]).max() <= bound, (axis, k)
    dist = np.linalg.norm(P - np.array([0.0, 0.0, 7.0]), axis=-1)
    assert np.abs(trace["c"] - dist[:, k]).max() <= quantisation_bound(dist) + f32 * dist.max(), k


def test_page_draws_and_the_slider_redraws(browser, quad_run, quad_page):
    open_page(browser, quad_page)
    assert severe(browser) == []
    img = canvas_image(browser)
    colours = len(np.unique(img.reshape(-1, 3), axis=0))
    drawn = np.mean(np.any(img < 250, axis=-1))
    assert colours > 50 and drawn > 0.01, (colours, drawn)  # axes, grid, agents, trails: not a blank canvas

    from mfcx._run_files import load_solution

    P = load_solution(quad_run / "solution.npz")[0]["states"][:, :, :3]
    check_trace(agent_trace(browser), P, 0)  # the page opens at step 0
    ms = redraw_to(browser, 8)
    img2 = canvas_image(browser)
    assert browser.execute_script("return window.mfcxViewer.step") == 8
    assert "step 8 / 8" in browser.find_element("id", "time").text
    check_trace(agent_trace(browser), P, 8)  # the slider's step, from the embedded data
    assert np.mean(np.any(img2 != img, axis=-1)) > 0.001, "the drawing did not change"
    print(f"\nslider redraw, 6 agents: {ms:.0f} ms")

    # the metric switch recolours and retitles the colour bar
    browser.execute_script(
        "const s = document.getElementById('metric'); s.value = 'nn'; s.dispatchEvent(new Event('change'));"
    )
    time.sleep(0.2)
    browser.execute_async_script(
        "const done = arguments[0]; (function w() { if (!window.mfcxViewer.busy) done(); else setTimeout(w, 10); })();"
    )
    title = browser.execute_script("return document.getElementById('plot')._fullData[0].marker.colorbar.title.text")
    assert title == "nearest-neighbour distance"

    # play runs through the steps from the start and stops at the end
    redraw_to(browser, 0)
    browser.find_element("id", "play").click()
    browser.execute_async_script(
        "const done = arguments[0], V = window.mfcxViewer;"
        "(function w() { if (!V.playing && V.step === 8) done(); else setTimeout(w, 20); })();"
    )
    assert browser.find_element("id", "play").text == "Play"
    assert severe(browser) == []


@pytest.mark.slow  # the 5,000-agent page is also loaded and timed by benchmarks/viewer.py
def test_5000_agents_51_steps_load_and_redraw(browser, tmp_path):
    """At 5,000 agents x 51 steps the page loads and each slider move redraws once, to that step's positions and
    colours (how fast is benchmarks/viewer.py's business: 0.44 s median there, 0.5-0.9 s beside other tests)."""
    from mfcx._run_files import load_solution

    run = synthetic_run(tmp_path, N=5000, n=50)
    P = load_solution(run / "solution.npz")[0]["states"][:, :, :3]
    t0 = time.perf_counter()
    path = viewer.write_viewer(run)
    build_s = time.perf_counter() - t0
    size_mb = path.stat().st_size / 1e6
    load_s = open_page(browser, path)
    check_trace(agent_trace(browser), P, 0)
    times = []
    for k in (10, 25, 50):
        before = browser.execute_script("return window.mfcxViewer.redraws")
        times.append(redraw_to(browser, k))
        assert browser.execute_script("return [window.mfcxViewer.step, window.mfcxViewer.redraws]") == [k, before + 1]
        check_trace(agent_trace(browser), P, k)
    assert severe(browser) == []
    print(
        f"\n5,000 agents x 51 steps: file {size_mb:.1f} MB, written in {build_s:.1f} s, loaded in {load_s:.1f} s, "
        f"slider redraws {', '.join(f'{t:.0f}' for t in times)} ms"
    )
    assert size_mb < 20  # README: 8.3 MB
    assert all(0 < t < 30_000 for t in times), times  # a hang guard (30x the slowest measured), not a speed target
