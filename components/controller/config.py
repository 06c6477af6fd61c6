"""The controller component's configuration (`objservo run controller --config FILE`).

`default.toml` beside this file shows every key. Gains of the practical law
(PracticalParameters) may be overridden in [practical]; its defaults suit the
pose noise the pipeline's estimator gives at 1–3 m.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import msgspec

from interfaces.config import RateHz, RobotId, Seconds, Section

Law = Literal["practical", "paper", "reconstruction", "park_kuipers", "timed"]
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]


class LimitsSection(Section, frozen=True):
    """Bounds of the strict laws (the practical law has its own in [practical])."""

    v_max_m_s: Positive = 0.5
    omega_max_rad_s: Positive = 1.0


class SearchSection(Section, frozen=True):
    """Finding the object again after a loss (components/controller/search.py)."""

    enabled: bool = True
    wait_s: Seconds = 1.0
    # The wait when the object was comfortably in view when lost (an occluder, not a move out of view).
    occluded_wait_s: Seconds = 6.0
    turn_rate_rad_s: Positive = 0.4
    max_turn_deg: Positive = 120.0
    backoff_speed_m_s: Positive = 0.15
    backoff_distance_m: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] = 1.0
    max_search_s: Seconds = 30.0


class ControllerConfig(Section, frozen=True):
    robot_id: RobotId = "robot1"
    law: Law = "timed"
    # Commands are re-sent at this rate between poses, so the driver's timeout stays fed.
    tick_rate_hz: RateHz = 50.0
    # A pose older than this (wall clock since it arrived) stops the robot.
    max_pose_age_s: Seconds = 0.25
    nominal_dt_s: Seconds = 1.0 / 30.0
    max_dt_s: Seconds = 1.0  # ≥ the loop's stale_reset_s: a gap of dropped frames is real time (loop.py)
    limits: LimitsSection = msgspec.field(default_factory=LimitsSection)
    # Overrides of components.controller.practical.PracticalParameters fields (angles in radians).
    practical: dict[str, Any] = msgspec.field(default_factory=dict)
    # Overrides of components.controller.timed.TimedParameters fields (angles in radians), law = "timed".
    timed: dict[str, Any] = msgspec.field(default_factory=dict)
    status_period_s: Seconds = 1.0
    # The taught reference model (relative to this file): where the object is, for the search.
    # "" : the object is taken to be 1.5 m ahead of the goal camera.
    model: str = ""
    search: SearchSection = msgspec.field(default_factory=SearchSection)
    # The camera's farthest distance from the object worth driving to: backing off (the timed law's for
    # room, the search's) ends there.  Beyond it the estimator has too few matches to act on; 5 m is the
    # farthest start `objservo sim-suite` makes (3.5 m from a goal 1.5 m in front of the bed).
    perception_range_m: Annotated[float, msgspec.Meta(gt=0.0, le=1e3)] = 5.0


def search_parameters(config: ControllerConfig):  # noqa: ANN201 - components.controller.search.SearchParameters
    from components.controller.search import SearchParameters

    s = config.search
    return SearchParameters(enabled=s.enabled, wait_s=s.wait_s, occluded_wait_s=s.occluded_wait_s, turn_rate=s.turn_rate_rad_s,
                            max_turn=math.radians(s.max_turn_deg), backoff_speed=s.backoff_speed_m_s,
                            backoff_distance=s.backoff_distance_m, max_search_s=s.max_search_s,
                            max_object_distance=config.perception_range_m)


def resolve_model(model_path: str, relative_to: str) -> str:
    """`model_path` as given if absolute, else relative to the config file's folder ("" stays "")."""
    from pathlib import Path

    if not model_path or Path(model_path).is_absolute():
        return model_path
    return str(Path(relative_to).parent / model_path)


def object_in_goal(model_path: str, relative_to: str) -> tuple[float, float]:
    """The object's centre (x forward, y left) [m] in the goal camera's planar frame: the median of the
    taught points (paper camera frame: x forward, y right)."""
    if not model_path:
        return (1.5, 0.0)
    import numpy as np

    from interfaces.reference_model import load_model

    points = load_model(resolve_model(model_path, relative_to)).points()
    return (float(np.median(points[:, 0])), -float(np.median(points[:, 1])))


def view_model_for(model_path: str):  # noqa: ANN201 - a components.controller.view.ViewModel, or None
    """The taught model's view (view.py), None without a model (the search then cannot tell an occlusion)."""
    return _view_model(model_path) if model_path else None


def _view_model(model_path: str):  # noqa: ANN202 - a components.controller.view.ViewModel
    """The taught model's points and calibration, for a law's keep-in-view guard (view.py)."""
    from components.controller.view import ViewModel
    from interfaces.reference_model import load_model

    model = load_model(model_path)
    return ViewModel(model.points(), model.calibration)


def build_law(config: ControllerConfig, model_path: str = ""):  # noqa: ANN201 - a components.controller.base.Controller
    """The configured law; `model_path`: the taught model, whose points and calibration the practical law
    uses to keep the object in view (view.py)."""
    from components.controller.adapters import reconstruction_controller, strict_paper_controller
    from components.controller.base import VelocityLimits
    from components.controller.park_kuipers import NavDockingController, ParkKuipersParameters
    from components.controller.practical import PracticalController, PracticalParameters

    limits = VelocityLimits(config.limits.v_max_m_s, config.limits.omega_max_rad_s)
    if config.timed and config.law != "timed":
        raise ValueError(f"[timed] is set but law is {config.law!r}")
    if config.law == "practical":
        known = set(PracticalParameters.__dataclass_fields__) - {"paper", "strict", "view"}
        unknown = set(config.practical) - known
        if unknown:
            raise ValueError(f"practical: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        overrides = dict(config.practical)
        if "filter" in overrides:
            from components.controller.pose_filter import filter_parameters_from_table

            defaults = PracticalParameters()
            overrides["filter"] = filter_parameters_from_table(
                overrides["filter"], "practical.filter", float(overrides.get("noise_xy", defaults.noise_xy)),
                float(overrides.get("noise_theta", defaults.noise_theta)))
        if model_path:
            overrides["view"] = _view_model(model_path)
        return PracticalController(PracticalParameters(**overrides))
    if config.practical:
        raise ValueError(f"[practical] is set but law is {config.law!r}")
    if config.law == "timed":
        from components.controller.timed import timed_controller_from_overrides

        overrides = {"max_object_distance": config.perception_range_m, **config.timed}
        if not model_path:
            return timed_controller_from_overrides(overrides)
        # Where the taught object is: the law's view clamp aims at it (not at a default 1.5 m ahead).
        return timed_controller_from_overrides(overrides, _view_model(model_path),
                                               object_in_goal(model_path, model_path)[0])
    if config.law == "paper":
        return strict_paper_controller(limits=limits)
    if config.law == "reconstruction":
        return reconstruction_controller(limits=limits)
    return NavDockingController(ParkKuipersParameters(v_max=config.limits.v_max_m_s,
                                                      omega_max=config.limits.omega_max_rad_s))


def check(config: ControllerConfig) -> None:
    if not config.nominal_dt_s <= config.max_dt_s:
        raise ValueError("nominal_dt_s must be ≤ max_dt_s")
    if not all(math.isfinite(v) for v in (config.max_pose_age_s, config.nominal_dt_s)):
        raise ValueError("timings must be finite")
