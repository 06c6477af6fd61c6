"""A recorded simulated run (`objservo sim`, which records by default), looked at from every side.

One run serves every test here (module fixture, about a minute and a half): the live view is
watched while it runs; then the file is checked with the seeking reader, against Foxglove's
JSON-schema rules, image by image and transform by transform, by the TypeScript @mcap/core
that Foxglove uses, by the offline replay of the estimator and controller cores, and its
report.html is opened in headless Chromium.

Node (with npm) and Chromium are installed by the tests when they are missing and this
process may install them (root with apt-get, or npm reaching its registry); a test skips,
saying why, only when the tool cannot be had.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from components.closed_loop.replay_cores import replay_cores
from components.closed_loop.replay_filter import parse_setting, replay_filter
from components.closed_loop.same_frames import compare_on_recording
from components.recorder.json_view import check_foxglove_schema
from interfaces import wire
from tests.protobuf_wire import bytes_field

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.zenoh]

REPO = Path(__file__).resolve().parents[1]
OBJSERVO = shutil.which("objservo", path=str(Path(sys.executable).parent)) or "objservo"
NPM_PACKAGES = ("@mcap/core@2", "protobufjs@7", "fzstd@0.1")
NPM_CACHE = Path(os.environ.get("OBJSERVO_NPM_CACHE", Path.home() / ".cache" / "objservo" / "npm"))
NODE_WINDOW_S = 12.0  # messages the Node reader decodes (its pure-JS zstd is slow); indexes: all


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    out = tmp_path_factory.mktemp("recorded") / "run"
    port = _free_port()
    log_path = out.parent / "sim.log"
    with open(log_path, "w") as log:
        sim = subprocess.Popen([OBJSERVO, "sim", "start_left", "--out", str(out), "--live", str(port)],
                               cwd=REPO, stdout=log, stderr=subprocess.STDOUT, text=True)
    live: dict[str, object] = {}
    try:
        deadline = time.monotonic() + 180
        recorder_pid = None
        while time.monotonic() < deadline and sim.poll() is None:
            text = log_path.read_text()
            found = re.search(r"started recorder \(pid (\d+)\)", text)
            if found and "live view on" in text:
                recorder_pid = int(found.group(1))
                break
            time.sleep(0.5)
        assert recorder_pid is not None, _why_it_ended(log_path.read_text())
        client = [sys.executable, "-m", "tests.foxglove_ws_client", f"ws://127.0.0.1:{port}", "--seconds", "6"]
        if "private network namespace" in log_path.read_text():
            # The run lives in its own network namespace: the client joins it, as a user would with
            # `nsenter`, or `objservo sim --transport socketcan` on a host with vcan0.
            flags = ["-n"] if os.geteuid() == 0 else ["-U", "-n", "--preserve-credentials"]
            client = ["nsenter", "-t", str(recorder_pid), *flags, *client]
        watched = subprocess.run(client, cwd=REPO, capture_output=True, text=True, timeout=90)
        assert watched.returncode == 0, watched.stderr
        live = json.loads(watched.stdout)
        sim.wait(timeout=300)
    finally:
        if sim.poll() is None:
            sim.terminate()
            sim.wait(timeout=30)
    return {"out": out, "live": live, "log": log_path.read_text()}


def _why_it_ended(log: str) -> str:
    """The launcher's lines and every error first (a component that exited early says why there), then the tail."""
    telling = [line for line in log.splitlines()
               if line.startswith("[launch") or "Error" in line or "ERROR" in line or "Traceback" in line]
    return "\n".join(telling[-60:]) + "\n--- tail ---\n" + log[-2000:]


def test_the_live_view_serves_images_and_transforms(recorded_run: dict[str, object]) -> None:
    live = recorded_run["live"]
    assert isinstance(live, dict)
    assert live["channels"].get("/robot1/camera/image") == "foxglove.CompressedImage"
    assert live["channels"].get("/tf") == "foxglove.FrameTransform"
    assert live["counts"].get("/robot1/camera/image", 0) > 0 and live["counts"].get("/tf", 0) > 0
    image = bytes.fromhex(live["first_payload_hex"]["/robot1/camera/image"])
    assert image[:1] == b"\x0a"  # field 1 (timestamp) first: a foxglove.CompressedImage protobuf


def _channels(path: Path):  # noqa: ANN202
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return summary


def test_the_run_left_an_indexed_recording_and_a_report(recorded_run: dict[str, object]) -> None:
    out = recorded_run["out"]
    assert isinstance(out, Path)
    assert (out / "run.mcap").is_file() and (out / "report.html").is_file(), recorded_run["log"][-3000:]
    summary = _channels(out / "run.mcap")
    assert summary is not None and summary.statistics.message_count > 1000
    assert summary.chunk_indexes and all(index.message_index_length > 0 for index in summary.chunk_indexes)
    names = {a.name for a in summary.attachment_indexes}
    assert {"config/estimator.toml", "config/controller.toml", "config/model.npz", "config/calibration.yaml",
            "config/scenario.toml"} <= names
    with open(out / "run.mcap", "rb") as stream:
        metadata = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    assert re.fullmatch(r"[0-9a-f]{40}", metadata["objservo"]["git_revision"])
    assert metadata["objservo"]["scenario"] == "start_left" and "models" in metadata
    topics = {c.topic for c in summary.channels.values()}
    assert "objservo/robot1/sim/camera_frame" not in topics  # the simulator's duplicate frame is not kept
    assert "objservo/robot1/camera/image" in topics


def test_every_viewable_schema_passes_foxglove_rules_and_every_exact_message_decodes(
        recorded_run: dict[str, object]) -> None:
    path = recorded_run["out"] / "run.mcap"  # type: ignore[operator]
    summary = _channels(path)
    foxglove_names = {"foxglove.CompressedImage", "foxglove.FrameTransform", "foxglove.PoseInFrame",
                      "foxglove.Log", "foxglove.CameraCalibration"}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        if channel.message_encoding == "json":
            assert schema.encoding == "jsonschema"
            assert check_foxglove_schema(json.loads(schema.data)) == [], channel.topic
        elif channel.message_encoding == "protobuf":
            assert schema.encoding == "protobuf" and schema.name in foxglove_names, channel.topic
        else:
            assert channel.message_encoding == "msgpack" and channel.topic.startswith("objservo/robot1/")
    images = 0
    with open(path, "rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages():
            if channel.message_encoding == "msgpack":
                wire.decode(message.data, wire.message_type_for(channel.metadata["zenoh_encoding"]),
                            key=channel.topic)
            elif channel.topic == "/robot1/camera/image" and images < 20:
                png = bytes_field(message.data, 2)
                decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
                assert decoded is not None and decoded.shape[:2] == (480, 640)
                images += 1
    assert images == 20


def test_the_transforms_form_one_tree_rooted_at_world(recorded_run: dict[str, object]) -> None:
    path = recorded_run["out"] / "run.mcap"  # type: ignore[operator]
    parents: dict[str, set[str]] = {}
    with open(path, "rb") as stream:
        for _schema, _channel, message in make_reader(stream).iter_messages(topics=["/tf"]):
            parent = bytes_field(message.data, 2).decode()
            child = bytes_field(message.data, 3).decode()
            parents.setdefault(child, set()).add(parent)
    assert {"robot", "camera", "camera_optical", "object", "goal", "camera_estimate"} <= set(parents)
    assert all(len(p) == 1 for p in parents.values()), parents  # one parent each
    for child in parents:
        seen, name = set(), child
        while name != "world":
            assert name not in seen and name in parents, f"{child} does not reach world"
            seen.add(name)
            name = next(iter(parents[name]))


def test_offline_replay_of_estimator_and_controller_reproduces_the_recorded_commands_bit_for_bit(
        recorded_run: dict[str, object]) -> None:
    result = replay_cores(recorded_run["out"] / "run.mcap")  # type: ignore[operator]
    assert result.poses_compared > 50 and result.steps_compared > 50 and result.commands_compared > 50
    assert result.identical, result.text()


def test_the_filter_replay_reproduces_the_acted_on_poses_and_applies_a_changed_setting(
        recorded_run: dict[str, object]) -> None:
    """`objservo replay-filter`: as recorded, the law's estimates are the recorded acted-on poses; a filter
    that needs ten consistent poses to acquire acts on fewer frames than the run's (three)."""
    path = recorded_run["out"] / "run.mcap"  # type: ignore[operator]
    same = replay_filter(path, {})
    assert same["as_recorded_identical"]
    assert same["replayed"] == same["recorded"] and same["recorded"]["all"]["samples"] > 100
    slower = replay_filter(path, dict([parse_setting("confirm_frames=10")]))
    assert slower["replayed"]["all"]["samples"] <= same["recorded"]["all"]["samples"] - 7
    with pytest.raises(ValueError, match="unknown keys"):
        replay_filter(path, {"no_such_field": 1.0})


def test_full_matching_on_the_recorded_frames_is_scored_beside_the_loops_own_pose(
        recorded_run: dict[str, object]) -> None:
    """`objservo same-frames`: every frame the estimator answered, matched in full again, on the same truth."""
    comparison = compare_on_recording(recorded_run["out"] / "run.mcap")  # type: ignore[operator]
    loop, full = comparison["loop"], comparison["full"]
    assert comparison["compared"] > 100 and loop["samples"] == full["samples"] == comparison["compared"]
    assert comparison["only_loop_valid"] + comparison["only_full_valid"] <= 0.05 * comparison["frames"]
    # Both are poses of start_left's frames against the simulator's truth: millimetres, not centimetres.
    for errors in (loop, full):
        assert errors["position_mm_p50"] < 5.0 and errors["position_mm_p99"] < 15.0, errors
        assert errors["heading_deg_p99"] < 0.3, errors


def test_a_replay_through_the_tracker_is_scored_on_the_same_frames(recorded_run: dict[str, object]) -> None:
    """`objservo same-frames --replay [--tracking KEY=VALUE]`: the loop's column from the recorded frames run
    again through the tracker. With tracking off the replay is full matching itself, frame for frame; with the
    run's own settings it is as true as the recorded loop; a key the tracker does not have is refused."""
    path = recorded_run["out"] / "run.mcap"  # type: ignore[operator]
    untracked = compare_on_recording(path, {"enabled": False})
    assert untracked["compared"] > 100 and untracked["only_loop_valid"] == untracked["only_full_valid"] == 0
    errors = untracked["paired_errors"]
    np.testing.assert_array_equal(errors[:, 0], errors[:, 1])
    np.testing.assert_array_equal(errors[:, 2], errors[:, 3])
    replayed = compare_on_recording(path, {})
    assert replayed["loop_source"].startswith("replayed") and replayed["compared"] > 100
    assert replayed["loop"]["position_mm_p50"] < 5.0 and replayed["loop"]["position_mm_p99"] < 15.0, replayed["loop"]
    assert replayed["loop"]["heading_deg_p99"] < 0.3, replayed["loop"]
    with pytest.raises(ValueError, match="no_such_key"):
        compare_on_recording(path, {"no_such_key": 1})


def _node_packages() -> Path:
    node_modules = NPM_CACHE / "node_modules"
    if all((node_modules / name.rsplit("@", 1)[0]).is_dir() for name in NPM_PACKAGES):
        return node_modules
    if shutil.which("npm") is None:
        pytest.skip("npm is not installed, so @mcap/core cannot be had")
    NPM_CACHE.mkdir(parents=True, exist_ok=True)
    if not (NPM_CACHE / "package.json").exists():
        (NPM_CACHE / "package.json").write_text('{"name": "objservo-mcap-check", "private": true}\n')
    installed = subprocess.run(["npm", "install", "--no-audit", "--no-fund", *NPM_PACKAGES], cwd=NPM_CACHE,
                               capture_output=True, text=True, timeout=600)
    if installed.returncode != 0:
        pytest.skip(f"npm could not install {NPM_PACKAGES}: {installed.stderr[-500:]}")
    return node_modules


def test_the_typescript_mcap_reader_foxglove_uses_reads_and_decodes_the_file(recorded_run: dict[str, object]) -> None:
    if shutil.which("node") is None:
        pytest.skip("node is not installed (Debian: apt-get install nodejs npm)")
    node_modules = _node_packages()
    path = recorded_run["out"] / "run.mcap"  # type: ignore[operator]
    result = subprocess.run(["node", str(REPO / "tests" / "node" / "read_mcap.mjs"), str(path), str(NODE_WINDOW_S)],
                            capture_output=True, text=True, timeout=600, env=dict(os.environ, NODE_PATH=str(node_modules)))
    assert result.returncode == 0, result.stderr
    read = json.loads(result.stdout)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        statistics = reader.get_summary().statistics
        end = statistics.message_start_time + int(NODE_WINDOW_S * 1e9)
        expected: dict[str, int] = {}
        for _schema, channel, _message in reader.iter_messages(starting_at=statistics.message_start_time,
                                                                ending_at=end):
            expected[channel.topic] = expected.get(channel.topic, 0) + 1
    assert read["messages"] == statistics.message_count
    assert {t: e["read"] for t, e in read["topics"].items() if e["read"]} == expected
    viewable = {t: e for t, e in read["topics"].items() if e["encoding"] in ("json", "protobuf")}
    assert any(e["encoding"] == "protobuf" and e["decoded"] for e in viewable.values())
    for topic, entry in viewable.items():
        assert entry["error"] is None and entry["decoded"] == entry["read"], topic
    tf = read["topics"]["/tf"]["sample"]
    assert tf["parent_frame_id"] == "world" and "rotation" in tf
    image = read["topics"]["/robot1/camera/image"]["sample"]
    assert image["format"] == "png" and image["frame_id"] == "camera_optical"


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)  # type: ignore[return-value]
    if os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "update", "-qq"], capture_output=True, timeout=600)
        subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "chromium"],
                       capture_output=True, timeout=900)
        if shutil.which("chromium"):
            return shutil.which("chromium")  # type: ignore[return-value]
    pytest.skip("no Chromium, and it cannot be installed here (Debian: apt-get install chromium)")


def _headless(tmp_path: Path, *arguments: str) -> subprocess.CompletedProcess[str]:
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
               "--allow-file-access-from-files", *arguments]
    return subprocess.run(command, capture_output=True, text=True, timeout=180)


def test_the_report_opens_in_headless_chromium_with_every_figure_loaded(recorded_run: dict[str, object],
                                                                        tmp_path: Path) -> None:
    page = (recorded_run["out"] / "report.html").resolve()  # type: ignore[operator]
    dom = _headless(tmp_path, "--virtual-time-budget=10000", "--dump-dom", page.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    expected = re.search(r'data-figures-expected="(\d+)"', dom.stdout)
    loaded = re.search(r'data-figures-loaded="(\d+)"', dom.stdout)
    assert expected and loaded and int(expected.group(1)) == 7
    assert loaded.group(1) == expected.group(1), dom.stdout[:2000]
    shot = tmp_path / "report.png"
    taken = _headless(tmp_path, "--window-size=1200,3000", f"--screenshot={shot}", page.as_uri())
    assert taken.returncode == 0 and shot.is_file(), taken.stderr[-2000:]
    picture = cv2.imread(str(shot))
    assert picture is not None and picture.shape[:2] == (3000, 1200)
    assert picture.std() > 10  # figures and a table, not a blank page
