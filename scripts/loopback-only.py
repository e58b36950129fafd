"""Run a command in a network namespace of its own whose one interface is the loopback, where the machine allows it.

    python scripts/loopback-only.py CMD [ARG ...]

`.ci/run` runs the test suite so: Ray's servers (the Ray tests' local clusters) listen on every interface of the
machine whatever their node address (Ray 2.61), and in such a namespace every interface is the loopback, so they
can be reached from this machine alone. The namespace is made with `unshare --net` (as root) or `unshare
--map-root-user --net` (an unprivileged user namespace); its loopback is brought up (an ioctl: no `ip` needed) and
checked with a connection before CMD runs in it. Where neither works (no `unshare`, no namespaces allowed), it says so
on stderr and runs CMD as it is. Its exit status is CMD's.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import socket
import struct
import subprocess
import sys

SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
IFREQ = "16sH22x"  # struct ifreq: the interface's name, then its flags (the union's first member), 40 bytes


def loopback_up() -> None:
    """Bring up this namespace's loopback and check that it carries a TCP connection."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        flags = struct.unpack(IFREQ, fcntl.ioctl(s, SIOCGIFFLAGS, struct.pack(IFREQ, b"lo", 0)))[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack(IFREQ, b"lo", flags | IFF_UP))
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        with socket.create_connection(server.getsockname(), timeout=5):
            pass


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python scripts/loopback-only.py CMD [ARG ...]", file=sys.stderr)
        return 2
    if argv[0] == "--inside":  # in the new namespace
        loopback_up()
        if argv[1:] == ["--probe"]:
            return 0
        os.execvp(argv[1], argv[1:])
    unshare = shutil.which("unshare")
    inside = [sys.executable, os.path.abspath(__file__), "--inside"]
    for flags in (["--net"], ["--map-root-user", "--net"]):
        if unshare and subprocess.run([unshare, *flags, *inside, "--probe"], capture_output=True).returncode == 0:
            os.execv(unshare, [unshare, *flags, *inside, *argv])
    print(
        "WARNING: scripts/loopback-only.py: no network namespace could be made here (unshare); running "
        f"{argv[0]} on this machine's network",
        file=sys.stderr,
    )
    os.execvp(argv[0], argv)
    return 1  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
