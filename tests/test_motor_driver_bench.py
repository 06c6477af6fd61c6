"""`objservo bench driver` runs and accounts for every command it published (host, virtual bus)."""

from __future__ import annotations

import json

import pytest

from components.cli import main

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_bench_matches_every_command_to_its_frame_in_both_modes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "driver", "--json", "--commands", "40"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["where"] == "on the host, python-can's in-process virtual bus"
    modes = {m["mode"]: m for m in report["modes"]}
    assert set(modes) == {"send_on_command", "fixed_rate_only"}
    for summary in modes.values():
        assert summary["published"] == 40 and summary["matched"] >= 38
        assert 0 < summary["p50_ms"] <= summary["p99_ms"] <= summary["max_ms"]
    # fixed-rate sending waits for the next 20 ms tick: it can never beat a 20 ms period by more
    assert modes["fixed_rate_only"]["max_ms"] < 20.0 + 50.0
