"""``scripts/loopback-only.py`` (how ``.ci/run`` runs the suite): the command runs in a network namespace whose one
interface is the loopback where the machine allows it, else on the machine's network with a WARNING; either way
with the command's own exit status."""

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "loopback-only.py"
# what the command inside reports: its interfaces, and whether a server on the loopback takes a connection
PROBE = (
    "import socket, sys\n"
    "names = [line.split(':')[0].strip() for line in open('/proc/net/dev').read().splitlines()[2:]]\n"
    "s = socket.socket(); s.bind(('127.0.0.1', 0)); s.listen(1)\n"
    "socket.create_connection(s.getsockname(), timeout=5).close()\n"
    "print(','.join(sorted(names)))\n"
    "sys.exit(7)\n"
)


def test_the_command_runs_with_its_own_status_on_the_loopback_alone_or_says_why_not():
    res = subprocess.run(
        [sys.executable, str(SCRIPT), sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 7, res.stderr  # the command's status, passed through
    if "WARNING" in res.stderr:  # no namespace here: said in one line, and the command ran on the machine's network
        assert "no network namespace could be made" in res.stderr
    else:
        assert res.stdout.strip() == "lo", (res.stdout, res.stderr)


def test_no_command_is_a_usage_error():
    res = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "usage" in res.stderr
