"""`objservo paper-cases`: the paper's simulation study (paper_cases.py)."""

from __future__ import annotations

import argparse


def _configure_paper_cases(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="where summary.json and the PNG figures go")
    parser.add_argument("--dt", type=float, default=0.01,
                        help="control period [s] (default 0.01, continuous-like; 0.0333 for 30 Hz)")
    parser.add_argument("--noise", action="store_true",
                        help="add Gaussian pose noise: σ = 2 mm on t_x, t_y and 0.05° on θ (seeded)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated time per run [s] (default 120)")
    parser.add_argument("--saturation", choices=("scale", "clip"), default="scale",
                        help="how the robot bounds (v, ω) in cases 3-4: one common factor, keeping the "
                             "curvature (default), or each clipped on its own")
    parser.add_argument("--no-figures", action="store_true", help="write summary.json only")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON instead of a Markdown table")


def _run_paper_cases(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from components.controller.paper_cases import (
        PoseNoise,
        markdown_table,
        run_metrics,
        run_study,
        write_figures,
        write_summary,
    )

    if not (args.dt > 0 and args.duration > args.dt):
        raise SystemExit("paper-cases: need dt > 0 and duration > dt")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    noise = PoseNoise() if args.noise else None
    runs = run_study(dt=args.dt, duration=args.duration, noise=noise, seed=args.seed, saturation=args.saturation)
    rows = [run_metrics(run) for run in runs]
    settings = {
        "dt_s": args.dt,
        "duration_s": args.duration,
        "noise": None if noise is None else {"sigma_xy_m": noise.sigma_xy, "sigma_theta_rad": noise.sigma_theta},
        "seed": args.seed,
        "saturation": args.saturation,
    }
    write_summary(rows, out / "summary.json", settings)
    if not args.no_figures:
        suffix = f" — dt = {args.dt:g} s" + (", pose noise 2 mm / 0.05°" if noise else ", ideal feedback")
        if args.saturation != "scale":
            suffix += f", {args.saturation}ped limits"
        write_figures(runs, out, suffix)
    if args.json:
        print(json.dumps({"settings": settings, "cases": rows}, indent=2))
    else:
        print(markdown_table(rows))
    return 0


def register(registry) -> None:  # noqa: ANN001 - components.cli.CommandRegistry
    registry.add(
        "paper-cases",
        "simulate the paper's four parking cases for every controller; write figures and summary.json",
        _configure_paper_cases,
        _run_paper_cases,
    )
    registry.add_bench("parking", "time to park of the timed, practical, strict paper and Park–Kuipers laws "
                       "(Nav2's limits and ours) against the turn–drive–turn floor, in the pure closed loop",
                       _configure_bench_parking, _run_bench_parking)
    registry.add_runnable("controller", "the parking controller: poses in, velocity commands out",
                          _configure_node, _run_node)


def _configure_node(parser: argparse.ArgumentParser) -> None:
    from pathlib import Path

    from interfaces import session

    parser.add_argument("--config", type=Path, default=Path(__file__).with_name("default.toml"),
                        help="controller configuration (TOML); default components/controller/default.toml")
    session.add_arguments(parser)


def _run_node(args: argparse.Namespace) -> int:
    from components.controller.node import run_controller
    from interfaces.config import ConfigError
    from interfaces.node import configure_logging
    from interfaces.session import settings_from_arguments

    configure_logging()
    try:
        return run_controller(args.config, settings_from_arguments(args))
    except ConfigError as error:
        raise SystemExit(f"controller: {error}") from None


def _configure_bench_parking(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    parser.add_argument("--starts", type=int, default=40, help="random starts in the spread (default 40)")
    parser.add_argument("--pushes", type=int, default=40,
                        help="starts of a parked robot whose object was pushed (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts and the noise (default 0)")
    parser.add_argument("--rate", type=float, default=30.0, help="control rate [Hz] (default 30)")
    parser.add_argument("--delay", type=int, default=2, help="camera-to-wheel delay [periods] (default 2)")
    parser.add_argument("--laws", default=None, help="comma-separated subset of the laws (default all)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="also write time_vs_reference.png and trajectories.png here")


def _run_bench_parking(args: argparse.Namespace) -> int:
    import json

    from components.controller.parking_bench import (
        LAWS,
        START_GROUPS,
        BenchConditions,
        markdown_report,
        run_bench,
        summarise,
        write_figures,
    )

    laws = tuple(args.laws.split(",")) if args.laws else LAWS
    unknown = set(laws) - set(LAWS)
    if unknown or not (args.rate > 0 and args.delay >= 0 and args.starts >= 0 and args.pushes >= 0):
        raise SystemExit(f"bench parking: laws from {LAWS}, rate > 0, delay ≥ 0, starts and pushes ≥ 0 "
                         f"(unknown: {unknown})")
    conditions = BenchConditions(rate_hz=args.rate, delay_periods=args.delay)
    results = run_bench(laws, args.starts, conditions, args.seed, pushed_count=args.pushes)
    if args.out:
        write_figures(results, args.out, conditions)
    settings = {"rate_hz": args.rate, "delay_periods": args.delay, "starts": args.starts, "pushes": args.pushes,
                "seed": args.seed}
    if args.json:
        print(json.dumps({"settings": settings, "summary": {group: summarise(results, prefix)
                                                           for group, _, prefix in START_GROUPS},
                          "runs": [r.row() for r in results]}, indent=2))
    else:
        print(markdown_report(results))
    return 0
