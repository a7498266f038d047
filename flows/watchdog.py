"""Run a command for as long as the process that started it lives.

    python flows/watchdog.py PARENT_PID [--rm DIR] -- COMMAND ...

A run's temporary Prefect server lives in a session of its own (so that a Ctrl-C of the run
reaches the run first and the server is stopped in order). A run killed with SIGKILL, or with
SIGTERM before its handler ran, never stops it. This script is that server's session leader: it
starts COMMAND in its own process group, and when PARENT_PID is gone (this process is
re-parented) it ends the whole group: SIGTERM, then SIGKILL after a grace period. A SIGTERM or
SIGINT to the watchdog itself is passed on to the group the same way. With ``--rm DIR`` the
folder DIR (the server's temporary home) is removed once COMMAND has ended, however it ended.
Exits with COMMAND's code.

Run as a file, not as a module: it imports nothing of consistentex (a few ms to start) and
works while the package is being replaced under it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

#: Seconds between two looks at the parent, and the grace between SIGTERM and SIGKILL.
POLL_S = 0.25
GRACE_S = 10.0


def _remove(folder: str | None) -> None:
    if folder:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)


def _end_group(child: subprocess.Popen, folder: str | None = None) -> int:
    """SIGTERM to every process of this group but this one, SIGKILL to what is left after
    ``GRACE_S``, then ``folder`` removed; returns the child's exit code."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the group signal below reaches us too
    try:
        os.killpg(os.getpgrp(), signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        code = child.wait(GRACE_S)
        _remove(folder)
        return code
    except subprocess.TimeoutExpired:
        pass
    try:
        child.kill()
        child.wait(5)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        pass
    _remove(folder)
    os.killpg(os.getpgrp(), signal.SIGKILL)  # whatever is left of the group, this process last
    return -9


def main(argv: list[str]) -> int:
    folder = None
    if len(argv) > 3 and argv[1] == "--rm":
        folder, argv = argv[2], [argv[0], *argv[3:]]
    if len(argv) < 3 or argv[1] != "--":
        print("usage: watchdog.py PARENT_PID [--rm DIR] -- COMMAND ...", file=sys.stderr)
        return 2
    parent = int(argv[0])
    stop = {"asked": False}

    def asked(signum, frame):
        stop["asked"] = True

    signal.signal(signal.SIGTERM, asked)
    signal.signal(signal.SIGINT, asked)
    if os.getppid() != parent:  # the parent died before we got here
        return 1
    child = subprocess.Popen(argv[2:])
    while child.poll() is None:
        if stop["asked"] or os.getppid() != parent:
            return _end_group(child, folder)
        time.sleep(POLL_S)
    _remove(folder)
    return child.returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
