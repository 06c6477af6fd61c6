"""Suite-wide pytest set-up: only what every area of the suite needs."""

from __future__ import annotations

from pathlib import Path

import pytest

VCAN_CHANNEL = "vcan0"


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Fail, loudly and early, a `vcan` test on a machine without vcan0.

    Such a test cannot say anything there; tests/run.sh runs the vcan tests on a
    real vcan0, inside User-Mode Linux when the host kernel has no CAN.
    """
    if item.get_closest_marker("vcan") and not Path("/sys/class/net", VCAN_CHANNEL).is_dir():
        pytest.fail(
            f"{item.nodeid} needs a real SocketCAN {VCAN_CHANNEL}, which this machine lacks: "
            "run it through `bash tests/run.sh` (inside User-Mode Linux when the host has no CAN)",
            pytrace=False,
        )


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """The SocketCAN interface that `vcan` tests use (tests/run.sh provides it)."""
    return VCAN_CHANNEL
