"""`objservo sim SCENARIO --out DIR`: the whole simulated system, end to end, in separate processes.

1. CAN transport: socketcan on vcan0 when this host has it; otherwise the run
   re-executes itself in a private network namespace (`unshare -n`, loopback
   only, a multicast route on lo) and uses python-can's udp_multicast bus
   there; otherwise it stops with how to create vcan0. Zenoh runs on 127.0.0.1
   in the same place, so a run inside a namespace cannot meet anything outside.
2. Teaching: the simulator renders the goal view (colour, depth, object mask,
   calibration) and `objservo teach` builds the reference model from it: sim
   depth, or (`--teach two-view`) a second view where the robot really stopped
   after backing from the goal under its motor driver, with the baseline its
   wheel odometry reports (deploy/launch/sim_teach_back.toml, teach_back.py).
3. Configs for every component in DIR/config/, then deploy/launch/sim.toml runs
   simulator, motor driver, camera source, matcher, estimator, controller and
   the scorer, which ends the run and writes DIR/summary.json and DIR/trajectory.png,
   and the recorder (DIR/run.mcap); after the run `objservo report` writes DIR/report.html.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path

from components.closed_loop.laws import controller_law_config
from components.launcher.spec import LaunchSpec, load_launch
from components.launcher.supervisor import Supervisor
from interfaces.keys import CAMERA_IMAGE, SIM_CAMERA_FRAME

REPO_DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
SIM_LAUNCH = REPO_DEPLOY / "launch" / "sim.toml"
TEACH_BACK_LAUNCH = REPO_DEPLOY / "launch" / "sim_teach_back.toml"
UDP_MULTICAST_GROUP = "239.74.163.2"  # python-can's default IPv4 group
ENV_IN_NAMESPACE = "OBJSERVO_SIM_NETNS"

VCAN_HELP = """\
objservo sim needs a CAN bus for the emulated motor controllers, and found none:
- this host has no usable vcan0, and
- a private network namespace (for python-can's udp_multicast bus on loopback)
  could not be made (`unshare -n` needs root or user namespaces).
Create a virtual CAN interface and run again:
    sudo modprobe vcan
    sudo ip link add dev vcan0 type vcan
    sudo ip link set up vcan0"""


class SimRunError(RuntimeError):
    pass


@dataclass(frozen=True)
class SharedWorld:
    """The world a robot's run is one of (`objservo sim-world` with several scenarios, sim/shared_world.py):
    every robot's scenario and id in order, and the spacing between their worlds."""

    scenarios: tuple[str, ...]
    robot_ids: tuple[str, ...]
    spacing_m: float

    def arguments(self) -> list[str]:
        """`objservo sim-world`'s arguments for this world."""
        return [*self.scenarios, *(arg for robot in self.robot_ids for arg in ("--robot", robot)),
                "--spacing", repr(self.spacing_m)]


@dataclass(frozen=True)
class SimRunOptions:
    scenario: str
    out: Path
    robot_id: str = "robot1"
    speed: float = 1.0
    transport: str = "auto"  # auto | socketcan | udp_multicast
    teach: str = "depth"  # depth | two-view
    two_view_baseline_m: float = 0.6
    hold_s: float = 3.0
    prepare_only: bool = False
    record: bool = True  # the recorder process: DIR/run.mcap, then DIR/report.html
    # False: every topic but the camera's images (39 MB for a one-minute run against 125-680 MB; what a suite keeps
    # to replay a rare event through the cores: poses, the controller's states, odometry, truth).
    record_images: bool = True
    live_port: int | None = None  # the recorder also serves a Foxglove live view on 127.0.0.1:PORT
    drive: str = "odrive"  # odrive | cia402: the wheel drives the simulator plays and the driver speaks
    law: str = "timed"  # the controller's law (components/controller/config.py Law)
    shared_world: SharedWorld | None = None  # None: the robot's own world; else taught in this one
    can_port: int | None = None  # udp_multicast's port for the motor driver (None: python-can's default)


def objservo_command() -> list[str]:
    """This installation's objservo command (the same interpreter and environment)."""
    exe = Path(sys.executable).with_name("objservo")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "components.cli"]


def socketcan_available(channel: str = "vcan0") -> bool:
    try:
        import can

        bus = can.Bus(interface="socketcan", channel=channel)
    except Exception:  # noqa: BLE001 - any failure means "not usable here"
        return False
    bus.shutdown()
    return True


def namespace_possible() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    flags = ["-n"] if os.geteuid() == 0 else ["-r", "-n"]
    probe = subprocess.run(["unshare", *flags, "true"], capture_output=True)
    return probe.returncode == 0


def choose_transport(requested: str) -> str:
    if os.environ.get(ENV_IN_NAMESPACE) == "1":
        return "udp_multicast"
    if requested in ("auto", "socketcan") and socketcan_available():
        return "socketcan"
    if requested == "socketcan":
        raise SimRunError(VCAN_HELP)
    if namespace_possible():
        return "udp_multicast-netns"
    raise SimRunError(VCAN_HELP)


def reexec_in_namespace(argv: list[str], why: str = "objservo sim: no SocketCAN here") -> int:
    """Run this same command again inside a fresh network namespace with lo up and a multicast route."""
    flags = ["-n"] if os.geteuid() == 0 else ["-r", "-n"]
    inner = ("ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$@\"")
    env = dict(os.environ, **{ENV_IN_NAMESPACE: "1"})
    print(f"{why}; running in a private network namespace (python-can udp_multicast on lo)", flush=True)
    child = subprocess.Popen(["unshare", *flags, "sh", "-c", inner, "sh", *argv], env=env)
    # unshare and sh exec into the command, so the child is the run itself: a SIGTERM or SIGINT sent to
    # this process alone (systemd, kill) must reach it, or this one ends and the run goes on orphaned with
    # every component it started (seen: `kill` on an `objservo sim` left the robot's processes running).
    # Its supervisor takes a repeated signal as the same stop, so Ctrl-C reaching both is harmless.
    forwarded = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
    if threading.current_thread() is not threading.main_thread():
        return child.wait()  # only the main thread may take signals; they are its caller's to handle
    previous = {signum: signal.signal(signum, lambda signum, _frame: child.send_signal(signum))
                for signum in forwarded}
    try:
        return child.wait()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run(command: list[str], what: str) -> None:
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise SimRunError(f"{what} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    print(result.stdout.strip(), flush=True)


def drive_back(options: SimRunOptions, can: tuple[str, str]) -> dict:
    """Back the robot from the goal under its motor driver by odometry (deploy/launch/sim_teach_back.toml);
    the report of `objservo sim-teach-back` (odometry baseline, the true pose reached)."""
    variables = {"out": str(options.out.resolve()), "scenario": options.scenario, "robot": options.robot_id,
                 "speed": str(options.speed), "can_interface": can[0], "can_channel": can[1],
                 "distance": str(options.two_view_baseline_m), "drive": options.drive}
    report = options.out / "teach_back" / "odometry.json"
    report.unlink(missing_ok=True)
    Supervisor(load_launch(TEACH_BACK_LAUNCH, variables), until="teach_back").run()
    if not report.exists():
        raise SimRunError(f"backing the robot for the second view failed: no {report}")
    back = json.loads(report.read_text())
    print(f"objservo sim: backed {back['true_baseline_m']:.4f} m (odometry {back['baseline_odometry_m']:.4f} m), "
          f"{back['lateral_m'] * 1e3:.1f} mm sideways, {back['yaw_deg']:.2f}° turned", flush=True)
    return back


def teach(options: SimRunOptions, config_dir: Path, can: tuple[str, str] = ("socketcan", "vcan0")) -> Path:
    teach_dir = options.out / "teach"
    objservo = objservo_command()
    # The teach view of a robot in a shared world is taken there: what else it sees is part of the world.
    world = ([options.scenario] if options.shared_world is None
             else [*options.shared_world.arguments(), "--snapshot-robot", options.robot_id])
    if options.shared_world is not None and options.teach != "depth":
        raise SimRunError("a robot of a shared world is taught from sim depth only (--teach depth)")
    _run([*objservo, "sim-world", *world, "--snapshot-goal", str(teach_dir)], "goal snapshot")
    model = config_dir / "model.npz"
    if options.teach == "depth":
        _run([*objservo, "teach", str(teach_dir / "color.png"), "--calibration", str(teach_dir / "calibration.yaml"),
              "--mask", str(teach_dir / "object_mask.png"), "--depth", str(teach_dir / "depth_mm.png"),
              "--depth-kind", "sim", "--out", str(model)], "teaching from sim depth")
    else:
        back = drive_back(options, can)
        back_dir = options.out / "teach_back"
        pose = back["back_pose"]
        _run([*objservo, "sim-world", options.scenario, "--snapshot-goal", str(back_dir), "--snapshot-pose",
              *pose_arguments(pose["x"], pose["y"], pose["yaw_deg"])], "snapshot where the robot backed to")
        _run([*objservo, "teach", "--two-view", str(teach_dir / "color.png"), str(back_dir / "color.png"),
              "--baseline", repr(back["baseline_odometry_m"]), "--calibration", str(teach_dir / "calibration.yaml"),
              "--mask", str(teach_dir / "object_mask.png"), "--out", str(model)], "two-view teaching")
    shutil.copy(teach_dir / "calibration.yaml", config_dir / "calibration.yaml")
    return model


def pose_arguments(*values: float) -> list[str]:
    """Numbers for an option that takes several (`--snapshot-pose X Y YAW_DEG`), written so that argparse reads
    each as a number: str() gives -1.7e-05 for a robot that ended 17 µm to the right, which argparse takes for an
    option (its negative-number pattern has no exponent) and the snapshot failed ("expected 3 arguments")."""
    return [f"{value:.12f}" for value in values]




def write_configs(config_dir: Path, robot_id: str, can_interface: str, can_channel: str,
                  drive: str = "odrive", law: str = "timed", can_port: int | None = None) -> None:
    """Minimal configs: every key not written takes the component's documented default."""
    driver_drive = ""
    if drive == "cia402":
        from interfaces.cia402 import SIM_NODE_IDS

        driver_drive = (f'drive = "cia402"\n[axes]\nleft_node_id = {SIM_NODE_IDS[0]}\n'
                        f'right_node_id = {SIM_NODE_IDS[1]}\n')
    files = {
        "camera.toml": f'robot_id = "{robot_id}"\nbackend = "sim"\ncalibration = "calibration.yaml"\n',
        "matcher.toml": f'robot_id = "{robot_id}"\nmodel = "model.npz"\nstamp_clock = "source"\n',
        "estimator.toml": f'robot_id = "{robot_id}"\nmodel = "model.npz"\n',
        "controller.toml": f'robot_id = "{robot_id}"\nmodel = "model.npz"\n' + controller_law_config(law),
        "motor_driver.toml": (f'robot_id = "{robot_id}"\n{driver_drive}[can]\ninterface = "{can_interface}"\n'
                              f'channel = "{can_channel}"\n'
                              + ("" if can_port is None else f"options = {{ port = {can_port} }}\n")),
    }
    for name, text in files.items():
        (config_dir / name).write_text(text)


def scenario_timing(scenario_name: str) -> tuple[float, float]:
    """(duration_s, not_before_s): the run may end early only after the scenario's last event."""
    from sim.scenario import load_scenario

    scenario = load_scenario(scenario_name)
    events = [0.0]
    events += [k.t_s for k in scenario.object.keyframes]
    events += [window.end_s for window in scenario.object.hidden]
    return float(scenario.scenario.duration_s), max(events)


@dataclass(frozen=True)
class PreparedRun:
    """A run folder ready to launch: the model taught, the configs written, the launch variables."""

    variables: dict[str, str]
    transport_label: str


def prepare_run(options: SimRunOptions, can_transport: str) -> PreparedRun:
    """Teach, write DIR/config/*.toml and DIR/run.json; `can_transport` from choose_transport()."""
    can_interface, can_channel = (("socketcan", "vcan0") if can_transport == "socketcan"
                                  else ("udp_multicast", UDP_MULTICAST_GROUP))
    label = "socketcan:vcan0" if can_transport == "socketcan" else "udp_multicast:netns-lo"
    print(f"objservo sim: CAN transport {label}", flush=True)
    options.out.mkdir(parents=True, exist_ok=True)
    config_dir = options.out / "config"
    config_dir.mkdir(exist_ok=True)
    write_configs(config_dir, options.robot_id, can_interface, can_channel, options.drive,
                  options.law, options.can_port)  # teaching uses the driver's
    teach(options, config_dir, (can_interface, can_channel))
    from sim.scenario import resolve_scenario_path

    shutil.copy(resolve_scenario_path(options.scenario), config_dir / "scenario.toml")  # recorded with the run
    duration, not_before = scenario_timing(options.scenario)
    variables = {"out": str(options.out.resolve()), "scenario": options.scenario, "robot": options.robot_id,
                 "speed": str(options.speed), "can_interface": can_interface, "can_channel": can_channel,
                 "duration": str(duration), "not_before": str(not_before), "transport": label,
                 "drive": options.drive}
    (options.out / "run.json").write_text(json.dumps({"variables": variables, "hold_s": options.hold_s}, indent=2))
    return PreparedRun(variables, label)


def run_simulation(options: SimRunOptions, argv: list[str]) -> int:
    transport = choose_transport(options.transport)
    if transport == "udp_multicast-netns":
        return reexec_in_namespace(argv)
    prepared = prepare_run(options, transport)
    spec = with_recorder(load_launch(SIM_LAUNCH, prepared.variables), options)
    if options.prepare_only:
        print(f"prepared {options.out}; run: objservo launch {SIM_LAUNCH} "
              + " ".join(f"--set {k}={v}" for k, v in prepared.variables.items()) + " --until scorer")
        return 0
    supervisor = Supervisor(spec, until="scorer")
    status = supervisor.run()
    record_startup(options.out / "summary.json", supervisor)
    recording = options.out / "run.mcap"
    if options.record and recording.is_file():
        report = subprocess.run([*objservo_command(), "report", str(recording)], capture_output=True, text=True)
        print(report.stdout.strip() if report.returncode == 0 else f"objservo sim: no report: {report.stderr}",
              flush=True)
    return status


def record_startup(summary_path: Path, supervisor: Supervisor) -> None:
    """Add how long the start-up took (launch → every component ready → the world's clock) to summary.json."""
    if not summary_path.is_file():
        return
    summary = json.loads(summary_path.read_text())
    tracker = supervisor.readiness
    summary["startup_s"] = None if supervisor.startup_s is None else round(supervisor.startup_s, 3)
    summary["ready_after_s"] = {} if tracker is None else {
        name: round(seconds, 3) for name, seconds in sorted(tracker.first_ready_s.items(), key=lambda kv: kv[1])}
    summary["restarts"] = {name: count for name, count in supervisor.restart_counts().items() if count}
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")


def with_recorder(spec: LaunchSpec, options: SimRunOptions) -> LaunchSpec:
    """The launch as sim.toml has it, without the recorder (--no-record), or with its live view, or
    recording no images (record_images False)."""
    if not options.record:
        return replace(spec, processes=tuple(p for p in spec.processes if p.name != "recorder"))
    extra: tuple[str, ...] = ()
    if options.live_port is not None:
        extra += ("--live", str(options.live_port))
    if not options.record_images:
        # The recorder's own default exclusion (the simulator's copy of each frame) and the camera's frames.
        extra += tuple(arg for topic in (SIM_CAMERA_FRAME, CAMERA_IMAGE) for arg in ("--exclude", topic.key(options.robot_id)))
    if not extra:
        return spec
    processes = tuple(replace(p, command=(*p.command, *extra)) if p.name == "recorder" else p
                      for p in spec.processes)
    return replace(spec, processes=processes)
