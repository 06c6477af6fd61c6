"""`reexec_in_namespace` (components/closed_loop/run.py): the run it starts in a private network namespace
is the process a stop signal must reach, whoever sends it."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from components.closed_loop.run import ENV_IN_NAMESPACE

REPO = Path(__file__).resolve().parents[1]

# The "run": says it is up, then on SIGTERM writes which signal and whether it was in the namespace.
RUN = """
import os, pathlib, signal, sys, time
out = pathlib.Path(sys.argv[1])
def stop(signum, _frame):
    out.with_suffix(".stopped").write_text(f"{signum} {os.environ.get(sys.argv[2], '')}")
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
out.write_text(str(os.getpid()))
time.sleep(60)
"""

OUTER = """
import sys
from components.closed_loop.run import reexec_in_namespace
sys.exit(reexec_in_namespace([sys.executable, "-c", *sys.argv[1:]], "test"))
"""


def _wait_for(path: Path, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.05)


def _ends(pid: int, timeout_s: float) -> bool:
    """Is `pid` gone within timeout_s? (An exited child may be a zombie until init reaps it.)"""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        if Path(f"/proc/{pid}/stat").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
            return True
        time.sleep(0.05)
    return False


def test_a_sigterm_to_the_command_reaches_the_run_in_the_namespace_and_both_end(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("this test needs unshare and ip (util-linux, iproute2: tests/run.sh installs them)")
    marker = tmp_path / "run.pid"
    outer = subprocess.Popen([sys.executable, "-c", OUTER, RUN, str(marker), ENV_IN_NAMESPACE], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for(marker)
        inner_pid = int(marker.read_text())
        assert inner_pid != outer.pid
        outer.send_signal(signal.SIGTERM)  # to the command alone, as systemd or `kill` would
        assert outer.wait(timeout=20) == 0
        stopped = marker.with_suffix(".stopped")
        _wait_for(stopped, 5.0)
        signum, in_namespace = stopped.read_text().split()
        assert int(signum) == signal.SIGTERM and in_namespace == "1"
        assert _ends(inner_pid, 5.0)  # the run ended with the command, not orphaned
    finally:
        if outer.poll() is None:
            outer.kill()
