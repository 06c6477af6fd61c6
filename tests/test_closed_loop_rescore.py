"""Filling in a run's missing metrics from its recording (components/closed_loop/rescore.py)."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest

from components.closed_loop.rescore import RESCORABLE, fill_in
from components.closed_loop.scoring import RunScore
from components.recorder.writer import RecordingWriter, WriterOptions, decode_for_view
from interfaces import wire
from interfaces.messages import ControllerMode, ControllerState, Header
from tests.test_closed_loop_scoring import FRAME_NS, truth


def _run(frames: int = 120) -> list[tuple[str, msgspec.Struct]]:
    """Out of view without a search for frames 10-19; hidden, then out of view while searching, 40-59."""
    messages: list[tuple[str, msgspec.Struct]] = []
    plan = {0: "approaching", 55: "searching", 62: "approaching"}
    for i in range(frames):
        drawn = not (10 <= i < 20 or 40 <= i < 60)
        frame = msgspec.structs.replace(truth(i, 0.0, 0.1, visible=drawn), object_hidden=40 <= i < 50)
        messages.append(("sim/ground_truth", frame))
        if i in plan:
            stamp = frame.header.stamp_ns + 1
            messages.append(("controller/state", ControllerState(
                header=Header(stamp_ns=stamp, source_stamp_ns=stamp), law="timed", mode=ControllerMode(plan[i]),
                z0=0.0, z1=0.0, z2=0.0, v=0.0, omega=0.0)))
    return messages


def _record(path: Path, messages: list[tuple[str, msgspec.Struct]]) -> None:
    writer = RecordingWriter(path, WriterOptions())
    for topic, message in messages:
        key = f"objservo/robot1/{topic}"
        encoding = wire.encoding_for(type(message))
        payload = wire.encode(message)
        found_type, header, _, problem = decode_for_view(key, encoding, payload)
        assert problem == ""
        writer.write_exact(key, encoding, payload, message.header.stamp_ns, found_type, header)
    writer.close()


def test_missing_metrics_are_filled_in_from_the_recording_as_the_live_scorer_would_have_scored_them(
        tmp_path: Path) -> None:
    messages = _run()
    _record(tmp_path / "run.mcap", messages)
    live = RunScore()
    for topic, message in messages:
        if topic == "sim/ground_truth":
            live.add_truth(message)  # type: ignore[arg-type]
        else:
            live.add_controller_state(message)  # type: ignore[arg-type]
    expected = live.summary("test")
    old = {key: value for key, value in expected.items() if key not in RESCORABLE}
    filled = fill_in(old, tmp_path)
    for key in RESCORABLE:
        assert filled[key] == pytest.approx(expected[key])
    assert filled["object_out_of_view_s"] == pytest.approx(20 * FRAME_NS * 1e-9)
    assert filled["object_out_of_view_unsearched_s"] == pytest.approx(10 * FRAME_NS * 1e-9)
    assert filled["rescored_from_recording"] == sorted(RESCORABLE)
    assert json.loads(json.dumps(filled)) == filled


def test_only_the_frames_the_live_scorer_saw_are_scored_and_its_own_figures_are_kept(tmp_path: Path) -> None:
    _record(tmp_path / "run.mcap", _run())
    # The live scorer ended at frame 15 (simulation time of frame 15 since the first): the stretch from
    # frame 10 is cut there, and the later ones never happened for it.
    ended_s = 15 * FRAME_NS * 1e-9
    old = {"converged": False, "sim_time_s": ended_s, "object_in_view_fraction": 0.123}
    filled = fill_in(old, tmp_path)
    assert filled["object_out_of_view_s"] == pytest.approx(5 * FRAME_NS * 1e-9)
    assert filled["object_in_view_fraction"] == 0.123
    assert fill_in(filled, tmp_path) is filled  # nothing missing: untouched
    assert fill_in({"converged": True}, tmp_path / "elsewhere") == {"converged": True}  # no recording


def test_a_recording_without_ground_truth_is_refused(tmp_path: Path) -> None:
    _record(tmp_path / "run.mcap", [m for m in _run() if m[0] == "controller/state"])
    with pytest.raises(ValueError, match="no sim/ground_truth"):
        fill_in({"converged": True}, tmp_path)

