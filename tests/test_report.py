"""``write_report`` / ``mfcx report``: the metrics table, every figure referenced and present, command and config."""

import html
import json
import os
import re
import subprocess
import sys

from mfcx.cli import main
from test_plots import EXPECTED_PX, N_STEPS, check_png, copy_run, gif_frames


def referenced(text: str) -> list[str]:
    return re.findall(r'(?:src|href)="([^"]+)"', text)


def test_report_html_has_table_figures_command_and_config(tmp_path):
    from mfcx.report import write_report

    run = copy_run("pd", tmp_path)
    path = write_report(run)  # no figures yet: drawn first
    assert path == run / "report.html"
    text = path.read_text()
    summary = json.loads((run / "summary.json").read_text())
    assert '<div id="summary"><table>' in text
    assert f"<th>outer_iterations</th><td>{summary['outer_iterations']}</td>" in text
    assert "<th>kernel_rel_error.pair_rel_error</th>" in text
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
