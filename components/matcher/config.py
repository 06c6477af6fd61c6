"""The matcher's configuration: a TOML file decoded into checked Structs (default.toml shows every key).

A bad value raises `ConfigError` naming the file and its key; paths are
relative to the file's folder.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from components.matcher.core import MatcherSettings
from components.matcher.subpixel import AlignmentSettings
from components.matcher.tracking import TrackingSettings
from interfaces.config import RobotId, load_toml_config

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default.toml")


class ConfigError(ValueError):
    """A configuration that must not be run; the message names the file and the key."""


class MatcherConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    robot_id: RobotId = "robot1"
    model: str = "model.npz"
    # How correspondences are stamped: "wall" = this host's clock when published;
    # "source" = the image's own stamp plus the time spent on it (keeps a simulated
    # run's messages in simulation time).
    stamp_clock: Literal["wall", "source"] = "wall"
    frame_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0
    status_period_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0
    # OpenCV's worker threads in this process (0: OpenCV's default, one per core). One: a tracked
    # frame is too short to gain from splitting, and the hand-offs cost CPU the other processes need.
    opencv_threads: Annotated[int, msgspec.Meta(ge=0, le=64)] = 1
    matcher: MatcherSettings = msgspec.field(default_factory=MatcherSettings)
    tracking: TrackingSettings = msgspec.field(default_factory=TrackingSettings)
    alignment: AlignmentSettings = msgspec.field(default_factory=AlignmentSettings)


def load_matcher_config(path: str | os.PathLike[str]) -> tuple[MatcherConfig, Path]:
    """The configuration and the folder its relative paths start from."""
    return load_toml_config(path, MatcherConfig, ConfigError), Path(path).resolve().parent
