"""The packages that drawing needs, and one line that says how to add them when one is missing.

matplotlib, pillow and plotly are base dependencies of mfcx (every user wants figures, and they are small next to
JAX), so a normal install has them all. An install without them (``pip install --no-deps``, a trimmed
environment, a broken wheel) must still solve and write its results: the command line then skips the figures
with one line naming the package and the command that adds it, and the commands that only draw (report, animate,
view) refuse with that line and exit status 2.
"""

from __future__ import annotations

import importlib

# what each drawing task imports (module name -> the pip package that provides it)
FIGURES = {"matplotlib": "matplotlib", "PIL": "pillow"}
VIEWER = {"plotly": "plotly"}


def missing(modules: dict[str, str]) -> list[str]:
    """The pip packages of ``modules`` that cannot be imported here."""
    out = []
    for module, package in modules.items():
        try:
            importlib.import_module(module)
        except ImportError:
            out.append(package)
    return out


def install_hint(packages: list[str]) -> str:
    """``"<names> not installed; add with: pip install <names>"`` for the message of a skip or a refusal."""
    names = " ".join(packages)
    return f"{', '.join(packages)} {'is' if len(packages) == 1 else 'are'} not installed; add with: pip install {names}"
