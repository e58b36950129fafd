#!/usr/bin/env bash
# A fresh virtual environment with mfcx and NO extras (`pip install -e .`), then the command line as a new user
# runs it: `mfcx presets` and a toy solve, which must exit 0 and write its results AND its figures (the drawing
# packages are base dependencies). Called by .ci/run; usable by hand: bash scripts/check-bare-install.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
WORK=$(mktemp -d "${TMPDIR:-/tmp}/mfcx-bare.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
"$PY" -m venv "$WORK/venv"
"$WORK/venv/bin/pip" install --quiet --upgrade pip
"$WORK/venv/bin/pip" install --quiet -e .
"$WORK/venv/bin/mfcx" presets >/dev/null
"$WORK/venv/bin/mfcx" solve quadrotor --agents 4 --out "$WORK/run" --quiet --no-exact \
    --set solver.max_outer=2 --set solver.lbfgs.iterations=3 --set problem.n=8 2>"$WORK/stderr" || {
    echo "check-bare-install: mfcx solve failed in a venv without extras:" >&2
    cat "$WORK/stderr" >&2
    exit 1
}
if grep -q Traceback "$WORK/stderr"; then
    echo "check-bare-install: a traceback in a venv without extras:" >&2
    cat "$WORK/stderr" >&2
    exit 1
fi
for f in summary.json solution.npz figures/trajectories.png figures/animation.gif; do
    [ -s "$WORK/run/$f" ] || { echo "check-bare-install: $f missing after a solve without extras" >&2; exit 1; }
done
echo "check-bare-install: OK (pip install -e . with no extras: solve, results and figures)"
