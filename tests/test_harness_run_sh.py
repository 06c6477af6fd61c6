"""tests/run.sh, the README's test command, never passes when a phase runs no tests."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

RUN_SH = Path(__file__).with_name("run.sh")
PYTEST_NO_TESTS_COLLECTED = "no tests collected (pytest exit 5)"


def run_sh(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    # TMPDIR in tmp_path: the harness keeps a failed UML run's files there, and pytest cleans it.
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    return subprocess.run(
        ["bash", str(RUN_SH), *args],
        env=dict(os.environ, TMPDIR=str(scratch)),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_a_host_run_that_collects_no_tests_fails(tmp_path: Path) -> None:
    (tmp_path / "tests").mkdir()
    result = run_sh(tmp_path, "--host-only", "-p", "no:cacheprovider", str(tmp_path / "tests"))
    assert result.returncode != 0, result.stdout
    assert f"host tests: FAILED: {PYTEST_NO_TESTS_COLLECTED}" in result.stdout


@pytest.mark.slow
def test_a_vcan_run_that_collects_no_tests_fails(tmp_path: Path) -> None:
    # Only a host test here: the vcan phase selects nothing.
    tests = tmp_path / "tests"
    tests.mkdir()
    (tests / "test_host_only.py").write_text("def test_host():\n    assert 2 * 2 == 4\n")
    result = run_sh(tmp_path, "--vcan-only", str(tests))
    assert result.returncode != 0, result.stdout
    assert "vcan tests: running" in result.stdout
    assert f"vcan tests: FAILED: {PYTEST_NO_TESTS_COLLECTED}" in result.stdout
