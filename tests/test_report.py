"""``write_report`` / ``mfcx report``: the metrics table (each value that of summary.json), every figure referenced
and present, command and config; ``--refresh`` redraws the figures from the run's data (and the MP4 through
ffmpeg, here a fake one that records what it is given)."""

import html
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import test_commands
import test_plots
from mfcx.cli import main
from test_plots import (
    EXPECTED_PX,
    N_STEPS,
    check_criteria,
    check_distances,
    check_dual,
    check_png,
    check_trajectories,
    copy_run,
    gif_frames,
    read_rows,
    run_arrays,
)

# fixtures shared with the command and figure tests
cli, fake_ffmpeg, drawn = test_commands.cli, test_commands.fake_ffmpeg, test_plots.drawn


def referenced(text: str) -> list[str]:
    return re.findall(r'(?:src|href)="([^"]+)"', text)


def check_summary_table(text: str, summary: dict) -> None:
    """Every row of the report's summary table is summary.json's value (floats printed to 6 significant digits:
    within 5e-6 relative), nested dicts as key.subkey, number lists as count, min and max; every key is shown."""
    table = text.split('<div id="summary">', 1)[1].split("</table>", 1)[0]
    rows = dict(re.findall(r"<tr><th>(.*?)</th><td>(.*?)</td></tr>", table))
    want = {}
    for key, val in summary.items():
        if isinstance(val, dict):
            want |= {f"{key}.{k}": v for k, v in val.items()}
        else:
            want[key] = val
    assert set(rows) == set(want), set(rows) ^ set(want)
    for key, val in want.items():
        shown = html.unescape(rows[key])
        if isinstance(val, list) and val and all(isinstance(x, (int, float)) for x in val):
            assert shown == f"{len(val)} values, min {min(val):.4g}, max {max(val):.4g}", key
        elif isinstance(val, list):  # other lists (e.g. the expansion's refinements) as they are
            assert shown == str(val), key
        elif isinstance(val, float):
            assert float(shown) == pytest.approx(val, rel=5e-6), key
        else:
            assert shown == str(val), key


def test_report_html_has_table_figures_command_and_config(tmp_path):
    from mfcx.report import write_report

    run = copy_run("pd", tmp_path)
    path = write_report(run)  # no figures yet: drawn first
    assert path == run / "report.html"
    text = path.read_text()
    summary = json.loads((run / "summary.json").read_text())
    assert '<div id="summary"><table>' in text
    assert f"<th>outer_iterations</th><td>{summary['outer_iterations']}</td>" in text
    check_summary_table(text, summary)
    assert '<pre id="command">mfcx solve quadrotor</pre>' in text
    assert html.escape((run / "config.toml").read_text()) in text
    assert "version.jax" in text and "device.platform" in text
    refs = referenced(text)
    for stem in EXPECTED_PX:
        assert f"figures/{stem}.png" in refs and f"figures/{stem}.svg" in refs, stem
    assert "figures/animation.gif" in refs
    for ref in refs:
        assert (run / ref).is_file() and (run / ref).stat().st_size > 0, ref


def test_report_md_embed_and_other_run_kinds(tmp_path):
    from mfcx.report import write_figures, write_report

    run = copy_run("coupled", tmp_path)
    write_figures(run, formats=("png",))
    md = write_report(run, fmt="md").read_text()
    assert "| kind | coupled |" in md and "| form | expanded |" in md and "mfcx coupled quadrotor" in md
    for ref in re.findall(r"\]\(([^)]+)\)", md):
        assert (run / ref).is_file(), ref
    page = write_report(run, embed=True).read_text()
    assert "data:image/png;base64," in page and "data:image/gif;base64," in page
    assert not [r for r in referenced(page) if r.startswith("figures/") and r.endswith(".png")]

    reused = copy_run("reuse", tmp_path)
    page = write_report(reused).read_text()
    assert "<th>reused from</th>" in page and "<th>kind</th><td>reuse</td>" in page


def test_report_command_line(tmp_path):
    run = copy_run("pd", tmp_path)
    env = {**os.environ, "MFCX_COMPILATION_CACHE": "off", "JAX_PLATFORMS": "cpu"}
    res = subprocess.run(
        [sys.executable, "-m", "mfcx.cli", "report", str(run), "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert str(run / "report.html") in res.stdout
    for stem, px in EXPECTED_PX.items():
        check_png(run / "figures" / f"{stem}.png", px)
    assert gif_frames(run / "figures" / "animation.gif")[0] == N_STEPS + 1


def test_report_bad_run_dir_exits_2_with_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run directory" in err[0]
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a run directory" in err[0]
    assert main(["report", str(tmp_path / "empty"), "--format", "pdf"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_report_refresh_redraws_the_figures_from_the_data(tmp_path, toy_quad_run, fake_ffmpeg, drawn, cli):
    """Without --refresh a run's figures are kept as they are (only missing ones are drawn); with it every one
    is drawn again from the run's files, in the --formats given, and the MP4 goes through ffmpeg."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(toy_quad_run, run)  # the CLI solve's figures (PNG, SVG, GIF), a float32 run
    fig = run / "figures"
    (fig / "trajectories.png").write_bytes(b"stale")
    svg = (fig / "criteria.svg").read_bytes()
    rc, out, _ = cli("report", str(run), "--quiet")
    assert rc == 0 and out == [f"report                   {run / 'report.html'}"]
    assert (fig / "trajectories.png").read_bytes() == b"stale" and drawn.figures == {} and not fake_ffmpeg.calls()

    rc, out, _ = cli("report", str(run), "--refresh", "--formats", "png", "--quiet")
    assert rc == 0 and out == [f"report                   {run / 'report.html'}"]
    for stem, px in EXPECTED_PX.items():
        check_png(fig / f"{stem}.png", px)
    assert (fig / "criteria.svg").read_bytes() == svg  # png only: the SVGs are left alone
    assert gif_frames(fig / "animation.gif") == (N_STEPS + 1, (400, 400))
    (call,) = fake_ffmpeg.calls()
    assert call["stdin_bytes"] == (N_STEPS + 1) * 400 * 400 * 4 and (fig / "animation.mp4").is_file()
    assert 'href="figures/animation.mp4"' in (run / "report.html").read_text()

    states, a, _ = run_arrays(run)  # what the redrawn figures show is the run's data
    assert sorted(drawn.figures) == sorted(EXPECTED_PX)
    check_trajectories(drawn.figures["trajectories"], states, np.arange(6))
    check_criteria(drawn.figures["criteria"], read_rows(run / "history.csv"), tol=0.5)
    check_distances(drawn.figures["distances"], states, T=1.0)
    check_dual(drawn.figures["dual"], a, T=1.0)
