"""`objservo sim SCENARIO --out DIR` (the main job) and `objservo sim-score` (its scorer process)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from components.closed_loop.laws import CLOSED_LOOP_LAWS


def _configure_sim(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario file or shipped name (start_left, start_right, start_far, "
                                         "bed_pushed, object_hidden)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="run folder: summary.json, trajectory.png, the taught model, configs, logs")
    parser.add_argument("--robot", default="robot1", help="robot id (default robot1)")
    parser.add_argument("--speed", type=float, default=1.0, help="simulation speed-up (default 1: real time)")
    parser.add_argument("--transport", choices=("auto", "socketcan", "udp_multicast"), default="auto",
                        help="CAN transport: socketcan on vcan0, or udp_multicast in a private network "
                             "namespace (auto: vcan0 if usable, else the namespace)")
    parser.add_argument("--teach", choices=("depth", "two-view"), default="depth",
                        help="teach from the simulator's depth image, or from two views with a baseline")
    parser.add_argument("--baseline", type=float, default=0.6,
                        help="two-view teaching: metres driven straight back from the goal (default 0.6; 0.3 m leaves "
                             "the far features too uncertain to keep)")
    parser.add_argument("--drive", choices=("odrive", "cia402"), default="odrive",
                        help="wheel drives: ODrive CANSimple (default) or CANopen CiA 402 profile velocity")
    parser.add_argument("--law", choices=CLOSED_LOOP_LAWS, default="timed",
                        help="the controller's law (default timed: Algorithm 1's structure, chosen for time under the "
                             "limits; practical: Algorithm 1 made robust in discrete time; paper: Algorithm 1 as "
                             "printed; park_kuipers: Nav2's docking law at 0.5 m/s, 1 rad/s; park_kuipers_ours: the same at "
                             "the timed law's 0.4 m/s, 0.8 rad/s)")
    parser.add_argument("--prepare-only", action="store_true",
                        help="teach and write the configs, print the launch command, do not run")
    parser.add_argument("--no-record", action="store_true", help="no DIR/run.mcap (and so no DIR/report.html)")
    parser.add_argument("--no-images", action="store_true",
                        help="record every topic but the camera's images (tens of MB a minute instead of hundreds)")
    parser.add_argument("--live", type=int, default=None, metavar="PORT",
                        help="serve the run to Foxglove live (WebSocket on 127.0.0.1:PORT, inside the run's "
                             "network namespace when it has one)")


def _run_sim(args: argparse.Namespace) -> int:
    from components.closed_loop.run import SimRunError, SimRunOptions, run_simulation

    if not args.speed > 0:
        raise SystemExit("--speed must be positive")
    options = SimRunOptions(scenario=args.scenario, out=args.out, robot_id=args.robot, speed=args.speed,
                            transport=args.transport, teach=args.teach, two_view_baseline_m=args.baseline,
                            prepare_only=args.prepare_only, record=not args.no_record, live_port=args.live,
                            drive=args.drive, law=args.law, record_images=not args.no_images)
    try:
        return run_simulation(options, [sys.argv[0], *sys.argv[1:]])
    except SimRunError as error:
        raise SystemExit(f"objservo sim: {error}") from None


def _configure_score(parser: argparse.ArgumentParser) -> None:
    from interfaces import session

    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--robot", default="robot1")
    parser.add_argument("--duration", type=float, required=True, help="simulation seconds at most")
    parser.add_argument("--not-before", type=float, default=0.0,
                        help="do not end before this simulation time (the scenario's last event)")
    parser.add_argument("--hold", type=float, default=3.0, help="parked this long (simulation s) ends the run")
    parser.add_argument("--position-tolerance", type=float, default=0.01, help="metres (default 0.01)")
    parser.add_argument("--heading-tolerance", type=float, default=0.5, help="degrees (default 0.5)")
    parser.add_argument("--can-transport", default="unknown")
    parser.add_argument("--title", default="objservo simulated run")
    session.add_arguments(parser)


def _run_score(args: argparse.Namespace) -> int:
    from components.closed_loop.scorer import ScorerOptions, run_scorer
    from components.closed_loop.scoring import Tolerance
    from interfaces.node import configure_logging
    from interfaces.session import settings_from_arguments

    configure_logging("WARNING")
    options = ScorerOptions(out=args.out, robot_id=args.robot, duration_s=args.duration,
                            not_before_s=args.not_before, hold_s=args.hold,
                            tolerance=Tolerance(args.position_tolerance, args.heading_tolerance),
                            can_transport=args.can_transport, title=args.title)
    return run_scorer(options, settings_from_arguments(args))


def _configure_bench(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--markdown", action="store_true", help="print the README's table and summary")
    parser.add_argument("--scenario", default="start_far", help="scenario to run (default start_far: a long approach)")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured window [s] (default 20)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds after the first valid pose before measuring")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    parser.add_argument("--verbose", action="store_true", help="print the components' logs")
    parser.add_argument("--frame-rate", type=float, default=None, metavar="HZ",
                        help="run the scenario's camera at HZ frames/s (default: the scenario's)")
    parser.add_argument("--no-tracking", action="store_true",
                        help="the matcher matches every frame in full (the reference path) instead of tracking")
    parser.add_argument("--tracking", action="append", default=[], metavar="KEY=VALUE",
                        help="a matcher [tracking] setting for this run (components/matcher/default.toml), "
                             "repeatable, e.g. --tracking reanchor_frames=30: to weigh a setting's cost")


def _tracking_overrides(pairs: list[str]) -> dict[str, object]:
    """KEY=VALUE pairs (the value in TOML: 30, 0.05, false) into the matcher's [tracking] table.  Checked
    against the keys and value types of the matcher's documented defaults (components/matcher/default.toml),
    so that a misspelt key stops here; the matcher checks the ranges as it starts."""
    import tomllib

    defaults = tomllib.loads((Path(__file__).parents[1] / "matcher" / "default.toml").read_text())["tracking"]
    overrides: dict[str, object] = {}
    for pair in pairs:
        key, separator, text = (part.strip() for part in pair.partition("="))
        if not separator or not key:
            raise SystemExit(f"--tracking {pair!r}: expected KEY=VALUE")
        if key not in defaults:
            raise SystemExit(f"--tracking {key}: not a [tracking] key; known: {', '.join(sorted(defaults))}")
        try:
            value = tomllib.loads(f"value = {text}")["value"]
        except tomllib.TOMLDecodeError as error:
            raise SystemExit(f"--tracking {pair!r}: the value is not TOML ({error})") from None
        default = defaults[key]
        number = (int, float) if isinstance(default, float) else type(default)
        if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, number):
            raise SystemExit(f"--tracking {key}: expected a value like {default!r}, got {value!r}")
        overrides[key] = value
    return overrides


def _run_bench(args: argparse.Namespace) -> int:
    from components.closed_loop.bench import BenchOptions, run_bench
    from components.closed_loop.run import SimRunError

    if not (args.seconds > 0 and args.warmup >= 0):
        raise SystemExit("--seconds must be positive and --warmup not negative")
    if args.frame_rate is not None and not 0 < args.frame_rate <= 1000:
        raise SystemExit("--frame-rate must be in (0, 1000] frames/s")
    options = BenchOptions(scenario=args.scenario, seconds=args.seconds, warmup_s=args.warmup, out=args.out,
                           as_json=args.json, verbose=args.verbose, frame_rate_hz=args.frame_rate,
                           tracking=not args.no_tracking, markdown=args.markdown,
                           tracking_overrides=_tracking_overrides(args.tracking))
    try:
        return run_bench(options, [sys.argv[0], *sys.argv[1:]])
    except SimRunError as error:
        raise SystemExit(f"objservo bench pipeline: {error}") from None


def _configure_replay_cores(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="a recording with its configs attached (objservo sim's run.mcap)")


def _run_replay_cores(args: argparse.Namespace) -> int:
    from components.closed_loop.replay_cores import replay_cores

    try:
        result = replay_cores(args.file)
    except ValueError as error:
        raise SystemExit(f"objservo replay-cores: {error}") from None
    print(result.text())
    return 0 if result.identical else 1


def _configure_same_frames(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", type=Path, nargs="+", metavar="FILE",
                        help="recordings with their configs attached (objservo sim's run.mcap)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of the tables")
    parser.add_argument("--replay", action="store_true",
                        help="the loop's column from the recorded frames run again through the tracker (the run's "
                             "settings, re-anchoring inline), not from the poses the loop recorded")
    parser.add_argument("--tracking", action="append", default=[], metavar="KEY=VALUE",
                        help="with --replay (implied): a matcher [tracking] setting changed for the replay, "
                             "repeatable, e.g. --tracking align_every=0")


def _run_same_frames(args: argparse.Namespace) -> int:
    from components.closed_loop.same_frames import (
        BLOCK_FRAMES,
        compare_on_recording,
        compare_scenarios,
        format_markdown,
        format_scenarios_markdown,
        no_worse,
    )

    results = []
    for path in args.files:
        try:
            comparison = compare_on_recording(
                path, _tracking_overrides(args.tracking) if args.replay or args.tracking else None)
        except (ValueError, OSError) as error:
            raise SystemExit(f"objservo same-frames: {error}") from None
        comparison["no_worse"] = no_worse(comparison)
        results.append(comparison)
    scenarios = compare_scenarios(results)
    if args.json:
        runs = [{key: value for key, value in r.items() if key != "paired_errors"} for r in results]
        print(json.dumps({"same_frames": runs, "scenarios": scenarios}, indent=2))
    else:
        print(format_markdown(results) + "\n\nEvery recording of a scenario together (paired moving-block "
              f"bootstrap, blocks of {BLOCK_FRAMES} frames):\n\n" + format_scenarios_markdown(scenarios))
    return 0


def _configure_replay_filter(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", type=Path, nargs="+", metavar="FILE",
                        help="simulated runs' recordings with their configs attached (objservo sim's run.mcap)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="settings",
                        help="a pose-filter field (components/controller/pose_filter.py FilterParameters) to change, "
                             "e.g. slip_sigma_per_sqrt_m=0; repeatable")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of the table")


def _run_replay_filter(args: argparse.Namespace) -> int:
    from components.closed_loop.replay_filter import format_markdown, parse_setting, replay_filter

    try:
        settings = dict(parse_setting(text) for text in args.settings)
        results = [replay_filter(path, settings) for path in args.files]
    except (ValueError, OSError) as error:
        raise SystemExit(f"objservo replay-filter: {error}") from None
    print(json.dumps(results, indent=2) if args.json else format_markdown(results))
    return 0 if all(result["as_recorded_identical"] for result in results) else 1


def _configure_teach_back(parser: argparse.ArgumentParser) -> None:
    from interfaces import session

    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="the JSON report to write")
    parser.add_argument("--robot", default="robot1")
    parser.add_argument("--distance", type=float, default=0.6, help="metres to back, by odometry (default 0.6)")
    parser.add_argument("--speed", type=float, default=0.15, help="backing speed, m/s (default 0.15)")
    session.add_arguments(parser)


def _run_teach_back(args: argparse.Namespace) -> int:
    from components.closed_loop.teach_back import TeachBackError, TeachBackOptions, run_teach_back
    from interfaces.node import configure_logging
    from interfaces.session import settings_from_arguments

    if not (args.distance > 0 and args.speed > 0):
        raise SystemExit("--distance and --speed must be positive")
    configure_logging("WARNING")
    options = TeachBackOptions(out=args.out, robot_id=args.robot, distance_m=args.distance, speed_m_s=args.speed)
    try:
        return run_teach_back(options, settings_from_arguments(args))
    except TeachBackError as error:
        raise SystemExit(f"objservo sim-teach-back: {error}") from None


def _configure_suite(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, required=True, metavar="N", help="seeds 0..N-1 (or --first-seed)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (default 1; each takes about one core)")
    parser.add_argument("--law", action="append", choices=CLOSED_LOOP_LAWS,
                        help="law to run, repeatable (default timed); e.g. --law timed --law practical --law paper "
                             "--law park_kuipers_ours for the side-by-side table")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="DIR/scenarios, DIR/<law>/seed_<n>/, DIR/summary.json, DIR/table.md")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: rebuild the table and DIR/summary.json from the runs already in DIR")
    parser.add_argument("--record", action="store_true",
                        help="record each run without its images (DIR/<law>/seed_<n>/run.mcap, tens of MB): a rare "
                             "event can then be read in Foxglove or replayed through the cores (replay-cores)")
    parser.add_argument("--rescore", action="store_true",
                        help="with --report-only: fill in, from each recorded run's run.mcap, the metrics its "
                             "scorer did not compute yet (components/closed_loop/rescore.py)")


def _run_suite(args: argparse.Namespace) -> int:
    from components.closed_loop.suite import SuiteOptions, run_suite

    if args.seeds < 1 or args.jobs < 1 or args.first_seed < 0:
        raise SystemExit("--seeds and --jobs must be at least 1, --first-seed not negative")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.rescore and not args.report_only:
        raise SystemExit("--rescore goes with --report-only (a new run is scored in full)")
    return run_suite(SuiteOptions(seeds=seeds, out=args.out, laws=args.law or ["timed"], jobs=args.jobs,
                                  report_only=args.report_only, record=args.record, rescore=args.rescore))


def _configure_faults(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario file or shipped name (start_far: the longest approach)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="run folder: faults.json, summary.json, launch.log")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND:PROCESS[:S]",
                        help="in turn, each while the wheels move: kill:NAME (SIGKILL; the launcher restarts it) "
                             "or stop:NAME:S (SIGSTOP for S seconds); NAME: sim, camera, matcher, estimator, "
                             "controller, motor_driver. Repeatable")
    parser.add_argument("--record", action="store_true", help="run the recorder too")
    parser.add_argument("--recorder-disk-mb", type=float, default=None, metavar="MB",
                        help="record onto a tmpfs of MB megabytes that fills during the run (needs root)")
    parser.add_argument("--markdown", action="store_true", help="print a table instead of JSON")


def _run_faults(args: argparse.Namespace) -> int:
    from components.closed_loop.faults import Fault, FaultRunOptions, FaultSpecError, run_faults
    from components.closed_loop.run import SimRunError

    try:
        faults = tuple(Fault.parse(text) for text in args.fault)
    except FaultSpecError as error:
        raise SystemExit(f"objservo sim-faults: {error}") from None
    if not faults and args.recorder_disk_mb is None:
        raise SystemExit("objservo sim-faults: give at least one --fault or --recorder-disk-mb")
    if args.recorder_disk_mb is not None and not 1 <= args.recorder_disk_mb <= 10_000:
        raise SystemExit("objservo sim-faults: --recorder-disk-mb must be in [1, 10000]")
    options = FaultRunOptions(scenario=args.scenario, out=args.out, faults=faults, record=args.record,
                              as_markdown=args.markdown, recorder_disk_mb=args.recorder_disk_mb)
    try:
        return run_faults(options, [sys.argv[0], *sys.argv[1:]])
    except (SimRunError, FaultSpecError) as error:
        raise SystemExit(f"objservo sim-faults: {error}") from None


def _configure_hosts(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario file or shipped name (start_far: the longest approach)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="run folder: hosts.json, summary.json, robot.log, compute.log, router.log, can.log")
    parser.add_argument("--fault", action="append", default=[], metavar="link:S|router",
                        help="in turn, each while the wheels move: link:S (the robot's link down for S seconds) "
                             "or router (SIGKILL of the router, started again 0.5 s later). Repeatable")
    parser.add_argument("--markdown", action="store_true", help="print a table instead of JSON")


def _run_hosts(args: argparse.Namespace) -> int:
    from components.closed_loop.hosts import HostFault, HostsError, run_hosts
    from components.closed_loop.run import SimRunError

    try:
        faults = tuple(HostFault.parse(text) for text in args.fault)
        return run_hosts(args.scenario, args.out, faults, as_markdown=args.markdown)
    except (HostsError, SimRunError) as error:
        raise SystemExit(f"objservo sim-hosts: {error}") from None


def _configure_fleet(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", type=int, required=True, metavar="N", help="how many robots (robot1..robotN)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="DIR/fleet.json, DIR/robotK/")
    parser.add_argument("--scenario", action="append", default=None,
                        help="robot k runs the k-th (cycled; default start_left, start_right, start_far)")
    parser.add_argument("--seconds", type=float, default=0.0,
                        help="load benchmark: run at least this long in simulation time (default 0: until parked)")
    parser.add_argument("--frame-rate", type=float, default=None, metavar="HZ", help="every camera at HZ")
    parser.add_argument("--half-resolution", action="store_true", help="every camera at half width and height")
    parser.add_argument("--markdown", action="store_true", help="print a table instead of JSON")
    parser.add_argument("--shared-world", action="store_true",
                        help="one simulated world for all the robots (one simulator, each robot's CAN bus on a "
                             "UDP port of its own, one network namespace; no root needed) instead of one each")
    parser.add_argument("--spacing", type=float, default=None, metavar="METRES",
                        help="--shared-world: how far apart the robots' scenarios are placed (default 4)")


def _run_fleet(args: argparse.Namespace) -> int:
    from components.closed_loop.fleet import DEFAULT_SCENARIOS, DEFAULT_SPACING_M, FleetOptions, run_fleet
    from components.closed_loop.hosts import HostsError
    from components.closed_loop.run import SimRunError

    if not 1 <= args.robots <= 20 or args.seconds < 0:
        raise SystemExit("objservo sim-fleet: --robots in 1..20, --seconds not negative")
    if args.frame_rate is not None and not 0 < args.frame_rate <= 120:
        raise SystemExit("objservo sim-fleet: --frame-rate in (0, 120]")
    if args.spacing is not None and not (args.shared_world and 0 < args.spacing < 1000):
        raise SystemExit("objservo sim-fleet: --spacing is for --shared-world, a positive distance")
    options = FleetOptions(robots=args.robots, out=args.out, scenarios=tuple(args.scenario or DEFAULT_SCENARIOS),
                           seconds=args.seconds, frame_rate_hz=args.frame_rate,
                           half_resolution=args.half_resolution, as_markdown=args.markdown,
                           shared_world=args.shared_world,
                           spacing_m=DEFAULT_SPACING_M if args.spacing is None else args.spacing)
    try:
        return run_fleet(options, [sys.argv[0], *sys.argv[1:]])
    except (SimRunError, HostsError) as error:
        raise SystemExit(f"objservo sim-fleet: {error}") from None


def register(registry) -> None:  # noqa: ANN001 - components.cli.CommandRegistry
    registry.add("sim", "run the simulated robot parking at the object, end to end, every component its own "
                 "process; writes DIR/summary.json, DIR/trajectory.png, DIR/run.mcap and DIR/report.html",
                 _configure_sim, _run_sim)
    registry.add("sim-suite", "random scenarios from seeds (starts, pushes, occlusions, exposure, lens, 10/30 Hz), "
                 "each run end to end in its own namespace, in parallel; DIR/summary.json and a table per law",
                 _configure_suite, _run_suite)
    registry.add("sim-faults", "the simulated run with faults injected in turn while the robot drives (SIGKILL, "
                 "SIGSTOP), its CAN bus captured: when the wheels stopped, when they drove again, whether it "
                 "parked; DIR/faults.json", _configure_faults, _run_faults)
    registry.add("sim-hosts", "the simulated robot and its compute on two hosts (network namespaces joined by a "
                 "veth pair, a Zenoh router between them), the link cut or the router restarted while it drives; "
                 "DIR/hosts.json", _configure_hosts, _run_hosts)
    registry.add("sim-fleet", "several simulated robots (robot1..robotN, each its own world, bus, pipeline and network "
                 "namespace, or with --shared-world all in one world) through one Zenoh router: each must park at its "
                 "own goal; with --seconds a load benchmark (frames, late commands, memory, router CPU); "
                 "DIR/fleet.json", _configure_fleet, _run_fleet)
    registry.add("sim-score", "score a simulated run from ground truth (the process that ends `objservo sim`)",
                 _configure_score, _run_score)
    registry.add("replay-filter", "a recorded run's poses through its law with other pose-filter settings: the "
                 "acted-on pose's error against the ground truth, as recorded and as replayed", _configure_replay_filter,
                 _run_replay_filter)
    registry.add("same-frames", "the pose a recorded run estimated against full matching on the very same "
                 "frames, both scored against the ground truth", _configure_same_frames, _run_same_frames)
    registry.add("replay-cores", "feed a recorded run's inputs through the estimator and controller cores and compare "
                 "their outputs with the recorded ones, bit for bit", _configure_replay_cores, _run_replay_cores)
    registry.add("sim-teach-back", "two-view teaching in simulation: back the robot from the goal under its "
                 "motor driver by odometry, report odometry against ground truth", _configure_teach_back,
                 _run_teach_back)
    registry.add_bench("pipeline", "the running system: per-stage and end-to-end latency (camera frame → CAN), "
                       "CPU per component, frames dropped", _configure_bench, _run_bench)
