"""`objservo run matcher --config FILE` and `objservo bench matcher [--json]`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _configure(parser: argparse.ArgumentParser) -> None:
    from interfaces import session

    parser.add_argument("--config", type=Path, required=True, metavar="FILE",
                        help="matcher TOML (see components/matcher/default.toml)")
    parser.add_argument("--model", type=Path, metavar="FILE", help="reference model (overrides the config's)")
    parser.add_argument("--log-level", default="INFO")
    session.add_arguments(parser)


def _run(args: argparse.Namespace) -> int:
    from components.matcher.config import ConfigError, load_matcher_config
    from components.matcher.node import run_matcher
    from interfaces.features import FeatureError
    from interfaces.node import configure_logging
    from interfaces.reference_model import ModelFormatError
    from interfaces.session import settings_from_arguments

    configure_logging(args.log_level)
    try:
        config, base_dir = load_matcher_config(args.config)
        return run_matcher(config, base_dir, settings_from_arguments(args), args.model)
    except (ConfigError, ModelFormatError, FeatureError) as error:
        print(f"objservo run matcher: {error}", file=sys.stderr)
        return 2


def _configure_bench(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of tables")
    parser.add_argument("--frames", type=int, default=20, help="timed frames per configuration")
    parser.add_argument("--sequence-frames", type=int, default=120, metavar="N",
                        help="with --scene sim: frames per shipped scenario in the tracking-vs-full replay "
                             "(0: skip it)")
    parser.add_argument("--only-tracking", action="store_true",
                        help="with --scene sim: only the tracking-vs-full replay, not the configurations")
    parser.add_argument("--paced", action="store_true",
                        help="with --scene sim: in the replay, one frame per camera period, idle between, as "
                             "in the running system (default: back to back, the CPU never idle)")
    parser.add_argument("--scene", choices=("synthetic", "sim"), default="synthetic",
                        help="synthetic textured box, or the simulator's renderer when available")


def _run_bench(args: argparse.Namespace) -> int:
    from components.matcher.bench import run_bench

    return run_bench(args)


def register(registry) -> None:  # noqa: ANN001 - components.cli.CommandRegistry
    from components.matcher.teach import commands as teach_commands

    teach_commands.register(registry)
    registry.add_runnable("matcher", "feature matcher: camera/image × reference model → matcher/correspondences",
                          _configure, _run)
    registry.add_bench("matcher", "matcher: per-frame time at 640x480, inliers, ±1 EV counts, "
                       "ORB/SIFT/AKAZE and preprocessing side by side", _configure_bench, _run_bench)
