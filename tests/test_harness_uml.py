"""The User-Mode Linux harness returns the guest's real verdict.

UML itself exits 0 whatever happens inside, so these tests boot it with tiny
throwaway test files (written to a temp dir the guest sees through hostfs) and
check that a pass gives 0, a failure gives pytest's failure status, a hang is
killed by the timeout, and the guest is a place where the project's vcan and
Zenoh tests can run.
"""

from __future__ import annotations

import dataclasses
import io
import os
import sys
import textwrap
from pathlib import Path

import pytest

from tests.vcan import harness

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 300.0
# Long enough for boot and pytest's start inside (a few seconds here), short
# enough to keep the suite quick; the started-marker proves the hang was reached.
HANG_TIMEOUT_S = 30.0
PYTEST_TESTS_FAILED = 1


@pytest.fixture(scope="module")
def kernel() -> harness.UmlKernel:
    try:
        return harness.find_uml_kernel()
    except harness.HarnessError as error:
        pytest.fail(f"the harness needs User-Mode Linux: {error}", pytrace=False)


def write_test(directory: Path, source: str) -> Path:
    path = directory / "test_inner.py"
    path.write_text(textwrap.dedent(source))
    return path


def run_inner(
    kernel: harness.UmlKernel, tmp_path: Path, source: str, timeout_s: float = RUN_TIMEOUT_S
) -> tuple[int, str]:
    """Run one throwaway test file inside UML; returns the harness's status and the guest's output."""
    inner_dir = tmp_path / "inner"
    inner_dir.mkdir()
    test_file = write_test(inner_dir, source)
    output = io.StringIO()
    code = harness.run_in_uml(
        [str(test_file), "-p", "no:timeout", "-q"],
        timeout_s,
        kernel=kernel,
        cwd=inner_dir,
        work_dir=tmp_path,
        output=output,
    )
    return code, output.getvalue()


def processes_mentioning(text: str) -> list[int]:
    """Pids whose command line holds ``text`` (UML's holds its run directory)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if text.encode() in (entry / "cmdline").read_bytes():
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def test_a_passing_inner_test_gives_zero_inside_a_sane_guest(kernel: harness.UmlKernel, tmp_path: Path) -> None:
    venv = Path(sys.prefix)
    code, output = run_inner(
        kernel,
        tmp_path,
        f"""
        import os, platform, sys, tempfile
        from pathlib import Path

        def test_guest():
            assert platform.release() == {kernel.version!r}  # the UML kernel, not the host's
            assert os.environ["OBJSERVO_IN_UML"] == "1"
            assert Path(sys.prefix) == Path({str(venv)!r})
            for name in ("HOME", "TMPDIR"):
                directory = Path(os.environ[name])
                assert directory.is_dir() and os.access(directory, os.W_OK)
            assert tempfile.gettempdir() == os.environ["TMPDIR"]
            mounts = {{line.split()[1]: line.split()[2] for line in Path("/proc/mounts").read_text().splitlines()}}
            assert mounts["/dev/shm"] == "tmpfs"
            for interface in ("lo", "vcan0"):
                assert int(Path("/sys/class/net", interface, "flags").read_text(), 16) & 1  # IFF_UP
        """,
    )
    assert code == 0, output
    assert "1 passed" in output


def test_a_failing_inner_test_makes_the_harness_fail(kernel: harness.UmlKernel, tmp_path: Path) -> None:
    code, output = run_inner(
        kernel,
        tmp_path,
        """
        def test_fails():
            assert 1 + 1 == 3
        """,
    )
    assert code == PYTEST_TESTS_FAILED, output
    assert "1 failed" in output


def test_a_hung_inner_run_is_killed_by_the_timeout(kernel: harness.UmlKernel, tmp_path: Path) -> None:
    started = tmp_path / "hang-started"
    code, output = run_inner(
        kernel,
        tmp_path,
        f"""
        import time
        from pathlib import Path

        def test_hangs():
            Path({str(started)!r}).write_text("started")
            while True:
                time.sleep(3600)
        """,
        timeout_s=HANG_TIMEOUT_S,
    )
    assert started.exists(), f"the inner test never started, so the hang was not reached:\n{output}"
    assert code == harness.EXIT_TIMEOUT, output
    assert "killed User-Mode Linux" in output
    assert processes_mentioning(str(tmp_path)) == []


def test_a_guest_that_cannot_load_can_reports_a_setup_failure(kernel: harness.UmlKernel, tmp_path: Path) -> None:
    broken = dataclasses.replace(kernel, modules=(tmp_path / "no-such-module.ko",))
    output = io.StringIO()
    code = harness.run_in_uml(["--version"], RUN_TIMEOUT_S, kernel=broken, work_dir=tmp_path, output=output)
    assert code == harness.EXIT_SETUP_FAILED, output.getvalue()
    assert "cannot load" in output.getvalue()


def test_zenoh_peers_talk_over_loopback_inside_the_guest(kernel: harness.UmlKernel, tmp_path: Path) -> None:
    code, output = run_inner(
        kernel,
        tmp_path,
        """
        import json, threading
        import zenoh

        def peer(listen, connect):
            config = zenoh.Config()
            config.insert_json5("mode", '"peer"')
            config.insert_json5("listen/endpoints", json.dumps(listen))
            config.insert_json5("connect/endpoints", json.dumps(connect))
            config.insert_json5("scouting/multicast/enabled", "false")
            return zenoh.open(config)

        def test_put_reaches_subscriber():
            received = []
            arrived = threading.Event()

            def on_sample(sample):
                received.append(sample.payload.to_bytes())
                arrived.set()

            with peer(["tcp/127.0.0.1:7447"], []) as publisher, peer([], ["tcp/127.0.0.1:7447"]) as subscriber:
                subscriber.declare_subscriber("objservo/test/uml", on_sample)
                # Retry: the peers' link and the subscription's declaration take a moment.
                for _ in range(300):
                    publisher.put("objservo/test/uml", b"hello from the guest")
                    if arrived.wait(0.1):
                        break
            assert received and set(received) == {b"hello from the guest"}
        """,
    )
    assert code == 0, output
    assert "1 passed" in output
