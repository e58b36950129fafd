"""An install without the drawing packages still solves, writes its results and exits 0 (issue 13, item 1).

matplotlib, pillow and plotly are base dependencies, so a normal install has them; these tests hide them for
real (an import hook that refuses them, in a fresh process) and check what a user then sees: one line naming
what is missing and the command that adds it, never a traceback. `.ci/run` also installs mfcx with no extras in
a fresh virtual environment and runs a toy solve with figures there.
"""

import json
import subprocess
import sys
import textwrap

import pytest

from helpers import ENV, TOY, assert_one_line_refusal, cli_in_process

HIDDEN = ("matplotlib", "PIL", "plotly", "mpl_toolkits")

PRELUDE = textwrap.dedent(
    f"""
    import importlib.abc, sys

    class _Hide(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {HIDDEN!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, _Hide())
    from mfcx.cli import main
    """
)


def _run_hidden(*commands: list[str]) -> subprocess.CompletedProcess:
    """Run ``mfcx.cli.main`` on each argument list in ONE fresh process whose drawing packages are hidden."""
    calls = "".join(f"rc = main({argv!r})\nprint('rc', rc, file=sys.stderr)\nassert rc == 0, rc\n" for argv in commands)
    return subprocess.run([sys.executable, "-c", PRELUDE + calls], capture_output=True, text=True, env=ENV, timeout=600)


def test_solve_resume_and_reuse_without_matplotlib_write_results_and_say_so_in_one_line(tmp_path):
    solve, reuse = tmp_path / "solve", tmp_path / "reuse"
    res = _run_hidden(
        ["solve", "quadrotor", "--agents", "4", "--out", str(solve), "--quiet", "--no-exact", *TOY],
        ["solve", "--resume", str(solve), "--set", "solver.max_outer=3", "--quiet", "--no-exact"],
        ["reuse", str(solve), "--agents", "3", "--out", str(reuse), "--quiet", "--no-exact"],
    )
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if not ln.startswith("rc ")]
    # each toy run also spends its outer iterations, and says so in a line of its own (tests/test_cli.py)
    budget = [ln for ln in lines if ln.startswith("mfcx: not converged in ")]
    assert len(budget) == 3, res.stderr
    assert [ln.split(" (then:")[0] for ln in lines if ln not in budget] == [
        "mfcx: figures skipped: matplotlib, pillow are not installed; add with: pip install matplotlib pillow"
    ] * 3, res.stderr
    assert res.stderr.count("rc 0") == 3
    assert json.loads((solve / "summary.json").read_text())["outer_iterations"] == 3  # the resume ran
    for run in (solve, reuse):
        summary = json.loads((run / "summary.json").read_text())
        assert summary["outer_iterations"] >= 1
        assert (run / "solution.npz").is_file() and not (run / "figures").exists()
        assert "figures skipped" in (run / "log.txt").read_text()


@pytest.fixture
def hidden_in_process(monkeypatch):
    import importlib

    from mfcx import _optional

    real = importlib.import_module

    def fake(name, *a, **kw):
        if name.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *a, **kw)

    monkeypatch.setattr(_optional.importlib, "import_module", fake)


@pytest.mark.parametrize(
    "command,what,packages",
    [
        ("report", "report", "matplotlib pillow"),
        ("animate", "animate", "matplotlib pillow"),
        ("view", "view", "plotly"),
    ],
)
def test_commands_that_only_draw_refuse_in_one_line(hidden_in_process, toy_quad_run, command, what, packages):
    rc, err, _ = cli_in_process([command, str(toy_quad_run)])
    assert_one_line_refusal(rc, err, f"{what} needs", f"add with: pip install {packages}")


def test_the_drawing_packages_are_base_dependencies():
    """pyproject: matplotlib, pillow and plotly in [project] dependencies, not only in an extra."""
    import tomllib
    from pathlib import Path

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    base = {dep.split(">")[0].split("=")[0].strip() for dep in project["dependencies"]}
    assert {"matplotlib", "pillow", "plotly"} <= base
