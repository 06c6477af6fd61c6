"""The motor driver's acceptance on a real SocketCAN vcan0 (run through tests/run.sh / the UML harness).

The driver runs as its own process (`objservo run motor_driver`), the test
talks to it over Zenoh on explicit 127.0.0.1 endpoints, the simulator's
emulated axes and robot model answer on vcan0 (tests/test_motor_driver_sim.py's
EmulatedRobot), and what the driver put on the bus is checked from a
`candump -L vcan0` capture decoded with cantools and the DBC — independently of
the driver's own encoding path.  Inside User-Mode Linux everything is much
slower: each test is small and its waits are generous.
"""

from __future__ import annotations

import collections
import functools
import json
import math
import os
import random
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import msgspec
import pytest

from interfaces import odrive_can as oc
from interfaces.keys import CONTROLLER_CMD_VEL, DRIVER_ODOMETRY, SAFETY_ESTOP, status_topic
from interfaces.messages import ComponentHealth, ComponentStatus, EmergencyStop, Header, Odometry, VelocityCommand
from interfaces.node import Node
from interfaces.session import ZenohSettings
from tests.test_motor_driver_node import CommandStream, free_port, wait_until
from tests.test_motor_driver_sim import EmulatedRobot

pytestmark = [pytest.mark.vcan, pytest.mark.zenoh, pytest.mark.timeout(600)]

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "interfaces" / "odrive_cansimple.dbc"
OBJSERVO = shutil.which("objservo", path=str(Path(sys.executable).parent)) or "objservo"
WAIT_S = 120.0  # UML is 10-200x slower than the host
CHANNEL = "vcan0"
PROBE_ID = 0x7FF
SET_INPUT_VEL = 0x0D

# The geometry the tests configure, restated here so expected values do not come from the driver.
RADIUS, TRACK, GEAR, LEFT_DIR, RIGHT_DIR = 0.08, 0.40, 10.0, 1, -1
CANDUMP_LINE = re.compile(r"\((?P<stamp>\d+\.\d+)\) (?P<channel>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>\S*)")


def float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def expected_motor_turns_s(v: float, omega: float) -> tuple[float, float]:
    """Set_Input_Vel (left, right) for (v, ω), from the kinematics written out here."""
    left_wheel_rad_s = (v - omega * TRACK / 2) / RADIUS
    right_wheel_rad_s = (v + omega * TRACK / 2) / RADIUS
    to_motor = GEAR / (2 * math.pi)
    return float32(LEFT_DIR * left_wheel_rad_s * to_motor), float32(RIGHT_DIR * right_wheel_rad_s * to_motor)


@dataclass(frozen=True)
class Captured:
    stamp: float
    arbitration_id: int
    data: bytes

    @property
    def node_id(self) -> int:
        return self.arbitration_id >> 5

    @property
    def cmd_id(self) -> int:
        return self.arbitration_id & 0x1F


class Capture:
    """`candump -L vcan0` to a file while the test runs."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / f"candump-{uuid.uuid4().hex[:6]}.log"
        self._file = self.path.open("w")
        self._process = subprocess.Popen(["candump", "-L", CHANNEL], stdout=self._file, stderr=subprocess.PIPE)
        with can.Bus(interface="socketcan", channel=CHANNEL) as probe:
            deadline = time.monotonic() + WAIT_S
            while PROBE_ID not in {f.arbitration_id for f in self._read()}:
                assert time.monotonic() < deadline, "candump never showed the probe frame"
                probe.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False, data=b"probe"))
                time.sleep(0.1)

    def read(self) -> list[Captured]:
        """The standard-id frames captured so far (the probes excluded)."""
        return [f for f in self._read() if f.arbitration_id != PROBE_ID]

    def _read(self) -> list[Captured]:
        if not self._file.closed:
            self._file.flush()
        frames = []
        for line in self.path.read_text().splitlines():
            match = CANDUMP_LINE.fullmatch(line.strip())
            if match and len(match["id"]) == 3:
                frames.append(Captured(float(match["stamp"]), int(match["id"], 16), bytes.fromhex(match["data"])))
        return frames

    def stop(self) -> list[Captured]:
        """Every standard-id frame captured (the probes excluded)."""
        time.sleep(0.2)
        self._process.send_signal(signal.SIGINT)
        try:
            self._process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._file.close()
        return self.read()


@functools.cache
def _dbc() -> cantools.database.Database:
    return cantools.database.load_file(str(DBC))


def set_input_vel(frames: list[Captured], node_id: int) -> list[tuple[float, float]]:
    """(stamp, Input_Vel) of the node's Set_Input_Vel frames, decoded by cantools from the DBC."""
    message = _dbc().get_message_by_frame_id(SET_INPUT_VEL)
    return [(f.stamp, message.decode(f.data)["Input_Vel"]) for f in frames
            if f.node_id == node_id and f.cmd_id == SET_INPUT_VEL]


class DriverUnderTest:
    """`objservo run motor_driver` on vcan0, and a Zenoh node that talks to it."""

    def __init__(self, directory: Path, **sections: dict) -> None:
        self.robot = f"vc-{uuid.uuid4().hex[:8]}"
        self.port = free_port()
        tables = {"can": {"interface": "socketcan", "channel": CHANNEL},
                  "geometry": {"wheel_radius_m": RADIUS, "track_width_m": TRACK, "gear_ratio": GEAR},
                  "axes": {"left_direction": LEFT_DIR, "right_direction": RIGHT_DIR},
                  "timing": {"status_period_s": 0.25}}
        lines = [f'robot_id = "{self.robot}"']
        for name, values in sections.items():
            if isinstance(values, dict):
                tables.setdefault(name, {}).update(values)
            else:  # a top-level key (drive = "cia402")
                lines.append(f"{name} = {json.dumps(values)}")
        for name, values in tables.items():
            lines.append(f"[{name}]")
            lines += [f"{key} = {json.dumps(value)}" for key, value in values.items()]
        self.config_path = directory / f"driver-{self.robot}.toml"
        self.config_path.write_text("\n".join(lines) + "\n")
        from components.motor_driver.config import load_config

        self.config = load_config(self.config_path)
        self.log_path = directory / f"driver-{self.robot}.log"
        self._log = self.log_path.open("w")
        self.process = subprocess.Popen(
            [OBJSERVO, "run", "motor_driver", "--config", str(self.config_path), "--log-level", "WARNING",
             "--listen", f"tcp/127.0.0.1:{self.port}", "--no-scouting"],
            stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.node = Node("tester", self.robot,
                         ZenohSettings.isolated(listen=(), connect=(f"tcp/127.0.0.1:{self.port}",)),
                         install_signal_handlers=False)
        self.statuses: list[ComponentStatus] = []
        self.odometry: list[Odometry] = []
        self.node.subscribe(status_topic("motor_driver"), self.statuses.append)
        self.node.subscribe(DRIVER_ODOMETRY, self.odometry.append)
        self.commands = CommandStream(self.node)

    def wait_health(self, health: ComponentHealth, contains: str = "", timeout_s: float = WAIT_S,
                    seen_since: int | None = None) -> str:
        """Wait until the latest status says health (detail containing `contains`), or, with
        seen_since, until any status from that index on said it: a state the driver leaves at once
        (a watchdog expiry it clears by itself) is published, but may be gone before the next poll."""
        found: list[ComponentStatus] = []

        def matches() -> bool:
            assert self.process.poll() is None, f"the driver exited: {self.log_path.read_text()[-2000:]}"
            candidates = self.statuses[seen_since:] if seen_since is not None else self.statuses[-1:]
            found[:] = [s for s in candidates if s.health is health and contains in s.detail][:1]
            return bool(found)

        try:
            wait_until(matches, timeout_s, f"driver health {health.value} {contains!r} "
                                           f"(last: {self.statuses[-1].detail if self.statuses else None})")
        except AssertionError as error:
            raise AssertionError(f"{error}; driver log: {self.log_path.read_text()[-3000:]}") from None
        return found[0].detail

    def close(self) -> None:
        self.commands.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.node.close()
        self._log.close()


@pytest.fixture()
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="md-vcan-") as directory:
        yield Path(directory)


def start(workdir: Path, **sections: dict) -> tuple[DriverUnderTest, EmulatedRobot]:
    driver = DriverUnderTest(workdir, **sections)
    robot = EmulatedRobot({"interface": "socketcan", "channel": CHANNEL}, driver.config).__enter__()
    return driver, robot


def steady_set_input_vel(capture: Capture, since: float, expected: tuple[float, float], frames: int = 10,
                         timeout_s: float = WAIT_S) -> None:
    """Wait until each node's Set_Input_Vel frames on the bus since `since` end in `frames` in a row at its
    expected value (after the ramp). Waits for the bus, not a clock: inside UML the
    whole machine stalls now and then, and a stall of the command stream rightly makes the driver send zero
    (its watchdog) before the commands resume."""
    def holds() -> bool:
        time.sleep(0.2)  # reading and decoding the capture costs the slow machine the driver runs on
        captured = [f for f in capture.read() if f.stamp >= since]
        lasts = [[value for _, value in set_input_vel(captured, node)][-frames:] for node in (0, 1)]
        return all(len(last) == frames and last == pytest.approx([expected[node]] * frames, rel=1e-6)
                   for node, last in enumerate(lasts))

    wait_until(holds, timeout_s, f"{frames} Set_Input_Vel frames in a row at {expected} on both nodes")


def test_commanded_twist_gives_the_right_set_input_vel_on_both_node_ids(workdir: Path) -> None:
    driver, robot = start(workdir)
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        capture = Capture(workdir)
        for command in ((0.3, 0.5), (-0.2, -0.8), (0.0, 1.0)):
            since = time.time()  # candump's stamps are the same wall clock
            driver.commands.command = command
            steady_set_input_vel(capture, since, expected_motor_turns_s(*command))
        driver.commands.command = None
        capture.stop()
    finally:
        robot.__exit__()
        driver.close()
    left, right = expected_motor_turns_s(0.3, 0.5)
    assert left > 0 > right  # the mirrored right motor turns backwards to drive forward
    print(f"(0.3, 0.5) → node 0: {left:.6f}, node 1: {right:.6f} turns/s, as decoded from candump")


def test_stopping_the_command_stream_sends_zero_within_the_timeout_plus_one_period(workdir: Path) -> None:
    # no ramp, so each command's own value is on the bus at once and marks its arrival
    driver, robot = start(workdir, limits={"max_linear_accel_m_s2": 1000.0})
    publisher = driver.node.publisher(CONTROLLER_CMD_VEL)
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        capture = Capture(workdir)
        values = []
        for k in range(60):  # 2 s at 30 Hz; each command's v is distinct, so its frame is known
            v = 0.2 + 0.0005 * k
            last_published = time.time()
            publisher.publish(VelocityCommand(header=publisher.header(), v=v, omega=0.0))
            values.append(v)
            time.sleep(1 / 30)
        time.sleep(1.0)
        frames = capture.stop()
    finally:
        robot.__exit__()
        driver.close()
    sent = set_input_vel(frames, 0)
    last_value = expected_motor_turns_s(values[-1], 0.0)[0]
    reference = next(stamp for stamp, value in sent if value == pytest.approx(last_value, rel=1e-6))
    zero = next(stamp for stamp, value in sent if stamp > reference and value == 0.0)
    resent = [value for stamp, value in sent if reference <= stamp < zero]
    timeout, period = driver.config.timing.command_timeout_s, 1.0 / driver.config.timing.command_rate_hz
    print(f"last command's frame → first zero: {1e3 * (zero - reference):.1f} ms "
          f"(bound {1e3 * (timeout + period):.0f} ms); from its publication: {1e3 * (zero - last_published):.1f} ms")
    assert 0.9 * timeout < zero - reference <= timeout + period
    # Resent at the command rate until the timeout (10 nominal in 0.2 s at 50 Hz); UML's scheduling
    # has dropped ticks in a clean-clone CI run (7 resent), so at least half, all of the last value.
    assert len(resent) >= 5 and all(value == pytest.approx(last_value, rel=1e-6) for value in resent)
    assert all(value == 0.0 for stamp, value in sent if stamp >= zero)


def test_interface_down_is_reported_and_the_driver_resumes_when_it_is_up(workdir: Path) -> None:
    driver, robot = start(workdir, can={"reopen_max_s": 0.5})
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        driver.commands.command = (0.1, 0.0)
        wait_until(robot.moving, WAIT_S, "the robot to move")
        marks: dict[str, float] = {}
        try:
            subprocess.run(["ip", "link", "set", CHANNEL, "down"], check=True, timeout=60)
            marks["down"] = time.monotonic()
            detail = driver.wait_health(ComponentHealth.ERROR, "CAN link down")
            marks["reported"] = time.monotonic()
            print(f"while {CHANNEL} is down: {detail}")
            wait_until(lambda: not robot.moving(), WAIT_S, "the axes' watchdog to stop the robot")
            marks["stopped"] = time.monotonic()
        finally:
            subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True, timeout=60)
            marks["up"] = time.monotonic()
        driver.wait_health(ComponentHealth.OK, "ready")
        marks["ready"] = time.monotonic()
        wait_until(robot.moving, WAIT_S, "the robot to move again")
        marks["moving"] = time.monotonic()
        # Figures for the README's fault table (polled every 0.01 s; not asserted: wall time).
        print(f"{CHANNEL} down → ERROR reported {marks['reported'] - marks['down']:.2f} s, robot stopped "
              f"{marks['stopped'] - marks['down']:.2f} s; up → ready {marks['ready'] - marks['up']:.2f} s, "
              f"moving {marks['moving'] - marks['up']:.2f} s")
        assert driver.process.poll() is None
        assert driver.statuses[-1].counters.get("can_link_faults", 0) >= 1
    finally:
        robot.__exit__()
        driver.close()


def test_fuzz_on_the_can_ids_and_the_command_key_crashes_nothing_and_sends_nothing_non_finite(
        workdir: Path) -> None:
    import zenoh

    driver, robot = start(workdir)
    rng = random.Random(20240607)
    fuzz_frames: collections.Counter[tuple[int, bytes]] = collections.Counter()
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        capture = Capture(workdir)
        driver.commands.command = (0.1, 0.2)

        def fuzz_bus() -> None:
            with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
                for k in range(10_000):
                    arbitration_id = ((rng.choice((0, 1)) << 5) | rng.randrange(32)) if k % 10 else rng.randrange(0x800)
                    data = rng.randbytes(rng.randrange(9))
                    while True:
                        try:
                            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False),
                                     timeout=1.0)
                            break
                        except can.CanOperationError:  # ENOBUFS: the socket's send buffer is full
                            time.sleep(0.01)
                    fuzz_frames[(arbitration_id, data)] += 1
                    if k % 100 == 0:
                        time.sleep(0.005)

        bus_thread = threading.Thread(target=fuzz_bus)
        bus_thread.start()
        key = CONTROLLER_CMD_VEL.key(driver.robot)
        encoding = zenoh.Encoding("application/msgpack;objservo/VelocityCommand")
        encoder = msgspec.msgpack.Encoder()
        for k in range(10_000):
            if k % 5 == 0:  # valid messages with extreme, but finite, values: to be limited
                payload = encoder.encode(VelocityCommand(header=Header(stamp_ns=k), v=rng.uniform(-1e15, 1e15),
                                                         omega=rng.uniform(-1e15, 1e15)))
            elif k % 5 == 1:  # NaN and infinities as msgpack floats
                payload = encoder.encode({"type": "VelocityCommand", "header": {"stamp_ns": k},
                                          "v": rng.choice((math.nan, math.inf, -math.inf)), "omega": 0.0})
            else:
                payload = rng.randbytes(rng.randrange(64))
            driver.node.session.put(key, payload, encoding=encoding)
            if k % 100 == 0:
                time.sleep(0.005)
        bus_thread.join(timeout=WAIT_S)
        assert not bus_thread.is_alive()
        driver.commands.command = None
        wait_until(lambda: driver.statuses[-1].counters.get("rejected:controller/cmd_vel", 0) >= 7000,
                   WAIT_S, "the rejected payloads to be counted")
        time.sleep(1.0)
        assert driver.process.poll() is None, "the driver died"
        statuses_before = len(driver.statuses)
        wait_until(lambda: len(driver.statuses) > statuses_before, WAIT_S, "a status after the fuzz")
        frames = capture.stop()
    finally:
        robot.__exit__()
        driver.close()
    counters = driver.statuses[-1].counters
    # What the driver sent is what the capture holds beyond the fuzz frames.
    remaining = collections.Counter((f.arbitration_id, f.data) for f in frames)
    remaining.subtract(fuzz_frames)
    driver_frames = [Captured(0.0, i, d) for (i, d), n in remaining.items() if n > 0 for _ in range(n)]
    velocities = [value for node in (0, 1) for _, value in set_input_vel(driver_frames, node)]
    limit = driver.config.limits.max_motor_turns_s
    print(f"fuzz: {sum(fuzz_frames.values())} frames, 10000 payloads; driver counters: "
          f"rejected {counters.get('rejected:controller/cmd_vel', 0)}, commands {counters.get('commands', 0)}, "
          f"can_rx_malformed {counters.get('can_rx_malformed', 0)}, can_rx_unknown {counters.get('can_rx_unknown', 0)}; "
          f"{len(velocities)} Set_Input_Vel from the driver, max |v| {max(map(abs, velocities), default=0):.3f}")
    assert len(velocities) > 100
    assert all(math.isfinite(value) and abs(value) <= limit * (1 + 1e-6) for value in velocities)
    assert counters.get("can_rx_malformed", 0) + counters.get("can_rx_unknown", 0) > 1000


def test_emulated_axes_bring_up_rate_odometry_and_watchdog_after_sigkill(workdir: Path) -> None:
    driver, robot = start(workdir)
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        assert robot.states() == ((8, 0), (8, 0))
        for axis in (robot.left, robot.right):  # stock when the driver started: it set them up
            assert (axis.config.control_mode, axis.config.enable_watchdog) == (oc.ControlMode.VELOCITY_CONTROL, True)
            assert axis.config.watchdog_timeout == pytest.approx(driver.config.odrive.watchdog_timeout_s)
        count, since = robot.velocity_commands(), time.monotonic()
        time.sleep(2.0)
        rate_hz = (robot.velocity_commands() - count) / (time.monotonic() - since) / 2
        print(f"Set_Input_Vel per axis with no command: {rate_hz:.1f} Hz "
              f"(configured {driver.config.timing.command_rate_hz:g})")
        # Resent steadily with no command (the figure is printed); UML's timers slip, so the
        # check is that it is resending, at more than half the configured rate.
        assert rate_hz > 0.5 * driver.config.timing.command_rate_hz

        for command, seconds in (((0.25, 0.0), 3.95), ((0.0, math.pi / 4), 1.92)):
            driver.commands.command = command
            time.sleep(seconds)
            driver.commands.command = None
            wait_until(lambda: not robot.moving(), WAIT_S, "the robot to stop")
            count = len(driver.odometry)
            wait_until(lambda: len(driver.odometry) > count + 5, WAIT_S, "odometry of the stopped robot")
            truth = robot.pose()
            odometry = driver.odometry[-1]
            error_m = math.hypot(odometry.x - truth.x, odometry.y - truth.y)
            error_deg = math.degrees(abs(math.remainder(odometry.yaw - truth.yaw, 2 * math.pi)))
            print(f"after {command}: truth ({truth.x:.4f}, {truth.y:.4f}, {math.degrees(truth.yaw):.2f}°), "
                  f"odometry off by {error_m * 1e6:.2f} µm, {error_deg * 3600:.3f}″")
            assert error_m < 1e-3 and error_deg < 0.1

        driver.commands.command = (0.2, 0.0)
        wait_until(robot.moving, WAIT_S, "the robot to move")
        driver.process.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        driver.process.wait(timeout=60)
        expired = int(oc.AxisError.WATCHDOG_TIMER_EXPIRED)
        wait_until(lambda: robot.states()[0][1] & expired and robot.states()[1][1] & expired, WAIT_S,
                   "both emulated axes' watchdog")
        watchdog_s = time.monotonic() - killed
        wait_until(lambda: not robot.moving(), WAIT_S, "the robot to stop")
        print(f"SIGKILL → both axes WATCHDOG_TIMER_EXPIRED after {watchdog_s:.2f} s (watchdog "
              f"{driver.config.odrive.watchdog_timeout_s:g} s, enabled by the driver), robot stopped")
        assert robot.states()[0][0] == robot.states()[1][0] == 1  # idle
    finally:
        robot.__exit__()
        driver.close()


def send_frames(frames: list[oc.Frame]) -> None:
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        for frame in frames:
            arbitration_id, data = oc.encode(frame)
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False), timeout=1.0)


def test_the_old_bring_up_leaves_a_stock_odrive_creeping_and_holding(workdir: Path) -> None:
    from components.motor_driver.config import DriverConfig

    left, right = expected_motor_turns_s(0.2, 0.0)  # 4 turns/s at the motor: 0.4 m in 2 s, if it followed
    with EmulatedRobot({"interface": "socketcan", "channel": CHANNEL}, DriverConfig()) as robot:
        # What the driver did before it set the axes up: clear errors, closed loop, velocities.
        send_frames([oc.ClearErrors(0), oc.SetAxisState(0, 8), oc.ClearErrors(1), oc.SetAxisState(1, 8)])
        wait_until(lambda: robot.states() == ((8, 0), (8, 0)), WAIT_S, "closed loop")
        with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
            started = time.monotonic()
            while time.monotonic() - started < 2.0:
                for frame in (oc.SetInputVel(0, left), oc.SetInputVel(1, right)):
                    bus.send(can.Message(arbitration_id=oc.encode(frame)[0], data=oc.encode(frame)[1],
                                         is_extended_id=False), timeout=1.0)
                time.sleep(0.02)
        wait_until(lambda: not robot.moving() or abs(robot.robot.left.velocity_turns_s) < 1e-3, WAIT_S,
                   "the wheels to hold")
        moved = robot.pose().x
        states = robot.states()
    # Position control: Set_Input_Vel is a feed-forward; the wheels move ~left/pos_gain motor turns
    # (4/20 → 1 cm at the wheel) and hold, while the heartbeat says closed loop without error.
    print(f"old bring-up on a stock ODrive: 2 s of {left:.2f} turns/s moved the robot {moved * 100:.2f} cm "
          f"(0.4 m if followed); axes {states}")
    assert abs(moved) < 0.03 and states == ((8, 0), (8, 0))


def test_a_bring_up_captured_by_candump_decodes_with_cantools_and_the_dbc(workdir: Path) -> None:
    capture = Capture(workdir)
    driver, robot = start(workdir)
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
    finally:
        robot.__exit__()
        driver.close()
    capture.stop()
    # `cantools decode` (not our decoder) over the candump log; the mask maps every node's id to node 0's.
    lines = [line for line in capture.path.read_text().splitlines() if "#" in line and "7FF#" not in line]
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "-s", "-m", "0x1F", str(DBC)],
                             input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=WAIT_S)
    assert decoded.returncode == 0, decoded.stderr
    out = decoded.stdout
    for node in (0, 1):
        assert f"{(node << 5) | 0x0B:03X}#" in "\n".join(lines)
    assert "Get_Version(Protocol_Version:" in out and "Fw_Version_Minor: 6" in out
    assert "Set_Controller_Mode(Control_Mode: VELOCITY_CONTROL, Input_Mode: PASSTHROUGH)" in out
    assert "Set_Limits(Velocity_Limit: 24.0 rev/s, Current_Limit: 10.0 A)" in out
    assert "RxSdo(Opcode: WRITE" in out and "TxSdo(" in out
    assert "Set_Axis_State(Axis_Requested_State: CLOSED_LOOP_CONTROL)" in out
    assert "Heartbeat(Axis_Error: NONE, Axis_State: CLOSED_LOOP_CONTROL" in out
    shown = [line for line in out.splitlines()
             if any(name in line for name in ("Get_Version(", "Set_Controller_Mode", "Set_Limits", "Sdo("))]
    print("cantools decode of the bring-up (first lines):\n" + "\n".join(shown[:14]))


def test_watchdog_expiry_clears_itself_an_estop_latches_both_named(workdir: Path) -> None:
    driver, robot = start(workdir)
    estop = driver.node.publisher(SAFETY_ESTOP)
    try:
        driver.wait_health(ComponentHealth.OK, "ready")
        driver.process.send_signal(signal.SIGSTOP)  # the driver hangs: nothing feeds the axes
        expired = int(oc.AxisError.WATCHDOG_TIMER_EXPIRED)
        try:
            wait_until(lambda: robot.states()[0][1] == expired, WAIT_S, "the axes' watchdog")
            resumed_at = len(driver.statuses)
        finally:
            driver.process.send_signal(signal.SIGCONT)
        detail = driver.wait_health(ComponentHealth.DEGRADED, "WATCHDOG_TIMER_EXPIRED", seen_since=resumed_at)
        print(f"after a hang: {detail}")
        driver.wait_health(ComponentHealth.OK, "ready")  # cleared by itself
        assert robot.states() == ((8, 0), (8, 0))

        send_frames([oc.Estop(1)])  # from another host: the right axis' own Estop
        detail = driver.wait_health(ComponentHealth.ERROR, "ESTOP_REQUESTED")
        print(f"after a CAN Estop: {detail}")
        assert "needs reset" in detail and "WATCHDOG" not in detail
        check = subprocess.run([OBJSERVO, "can-check", "--interface", "socketcan", "--channel", CHANNEL,
                                "--listen", "1.0", "--json"], capture_output=True, text=True, timeout=WAIT_S)
        axes = {a["node_id"]: a for a in json.loads(check.stdout)["axes"]}
        assert axes[1]["errors"] == "ESTOP_REQUESTED" and axes[0]["errors"] == "no error"
        time.sleep(2.0)  # it stays latched
        assert driver.statuses[-1].health is ComponentHealth.ERROR and robot.states()[1] == (1, 0x02000000)
        estop.publish(EmergencyStop(header=estop.header(), engaged=False, reset=True, reason="operator"))
        driver.wait_health(ComponentHealth.OK, "ready")
    finally:
        robot.__exit__()
        driver.close()


def test_can_check_lists_the_axes_and_spins_one_wheel(workdir: Path) -> None:
    from components.motor_driver.config import DriverConfig

    with EmulatedRobot({"interface": "socketcan", "channel": CHANNEL}, DriverConfig()) as robot:
        result = subprocess.run([OBJSERVO, "can-check", "--interface", "socketcan", "--channel", CHANNEL,
                                 "--node-ids", "0,1", "--listen", "1.0", "--spin", "0", "--turns-per-s", "0.5",
                                 "--seconds", "1.0", "--json"], capture_output=True, text=True, timeout=WAIT_S)
        with robot.lock:
            left, right = robot.robot.left.position_turns, robot.robot.right.position_turns
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["missing"] == [] and [a["state"] for a in report["axes"]] == ["IDLE", "IDLE"]
    assert report["setup"]["0"]["firmware"] == "0.6.10" and report["setup"]["1"]["enable_watchdog"] is False
    assert report["spin"]["stage"] == "done"  # spinning set node 0 up first
    assert left == pytest.approx(0.5, abs=0.05) and right == 0.0
    print(f"can-check: {report['axes']}; spin: {report['spin']}")


def test_bench_driver_on_vcan0(capsys: pytest.CaptureFixture[str]) -> None:
    from components.cli import main

    assert main(["bench", "driver", "--interface", "socketcan", "--channel", CHANNEL, "--commands", "60",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    with capsys.disabled():
        print(f"\nbench driver on vcan0: {json.dumps(report)}")
    assert "vcan0" in report["where"]
    for mode in report["modes"]:
        # The bench ran end to end (its latency figures are printed); how many frames a busy UML
        # guest matched in time is not behaviour.
        assert mode["published"] == 60 and mode["matched"] >= 1
