"""`objservo bench parking`: time to park of every law, against the turn–drive–turn floor.

The fast pure closed loop of paper_cases.py, made closer to the robot: the law runs
at `rate_hz` on the true relative pose plus Gaussian noise that grows with the
distance to the object, its commands reach the wheels `delay_periods` periods late
(the camera-to-wheel delay) through a first-order motor lag, and the wheels' own
acceleration is bounded.  The world unicycle is integrated exactly in sub-steps.

Starts: the shipped scenarios' (sim/scenarios, written here in the goal's frame so
this module needs no simulator), the paper's four cases, and a seeded spread: 1.5–3.5 m
from the goal, bearing (seen from the goal, off its axis away from the object) up to
±60°, heading up to ±30° off the direction to the object.

A run "parks" at the first time after which the true error stays within 1 cm and 0.5°
to the end of the run; "stopped" is when the law last commanded motion.  The object's
bearing is that of the point `object_distance` ahead of the goal on its axis.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from interfaces.chained import chained_state_from_pose
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose
from interfaces.reference_time import MotionLimits, turn_drive_turn

from .adapters import strict_paper_controller
from .base import Command, Controller, VelocityLimits, limit_velocity
from .kinematics import integrate_unicycle
from .park_kuipers import NavDockingController, ParkKuipersParameters
from .practical import PracticalController, PracticalParameters
from .timed import TimedController, TimedParameters, object_bearing

__all__ = [
    "BenchConditions",
    "LAWS",
    "SHIPPED_STARTS",
    "START_GROUPS",
    "ParkingResult",
    "make_law",
    "markdown_report",
    "pushed_starts",
    "random_starts",
    "run_bench",
    "simulate_parking",
    "summarise",
    "write_figures",
]

GOAL = Pose2D(0.0, 0.0, 0.0)
OBJECT_DISTANCE_M = 1.5  # the shipped goal: 1.5 m in front of the bed's foot, facing it
CAMERA_HALF_FOV_DEG = math.degrees(math.atan(320.0 / 525.0))  # sim camera: 640 px wide, f = 525 px
PARKED_XY_M = 0.01
PARKED_HEADING_DEG = 0.5
OUR_LIMITS = MotionLimits(v_max=0.4, omega_max=0.8, accel_max=1.0, alpha_max=2.0)
NAV2_DOCKING_V_MAX = 0.25  # opennav_docking's default v_linear_max


def _shipped(x: float, y: float, yaw_deg: float) -> Pose2D:
    """A scenario's world start in the frame of the shipped goal (1.5 m in front of the bed, facing it)."""
    return Pose2D(x, y, math.radians(yaw_deg)).relative_to(Pose2D(1.5, 0.0, math.pi))


# sim/scenarios/*.toml [robot] start (object_hidden starts as start_right, bed_pushed as start_left).
SHIPPED_STARTS: dict[str, Pose2D] = {
    "start_left": _shipped(3.3, 1.0, 195.0),
    "start_right": _shipped(3.1, -1.2, 160.0),
    "start_far": _shipped(3.9, 0.25, 172.0),
}


def _paper_case_starts() -> dict[str, tuple[Pose2D, Pose2D]]:
    from .paper_cases import PAPER_CASES

    return {f"paper_case{case.number}": (case.initial, case.target) for case in PAPER_CASES}


def random_starts(count: int, seed: int = 0) -> dict[str, Pose2D]:
    """Starts in the goal frame: 1.5–3.5 m away, bearing ±60° off the axis, heading ±30° off the object."""
    rng = np.random.default_rng(seed)
    starts = {}
    for k in range(count):
        distance = rng.uniform(1.5, 3.5)
        bearing = math.radians(rng.uniform(-60.0, 60.0))
        x, y = -distance * math.cos(bearing), distance * math.sin(bearing)
        to_object = math.atan2(-y, OBJECT_DISTANCE_M - x)
        starts[f"random{k:02d}"] = Pose2D(x, y, to_object + math.radians(rng.uniform(-30.0, 30.0)))
    return starts


def pushed_starts(count: int, seed: int = 0, max_shift_m: float = 0.5, max_turn_deg: float = 25.0) -> dict[str, Pose2D]:
    """Starts in the goal frame of a robot that was parked when the object was pushed: the object's centre
    (`OBJECT_DISTANCE_M` ahead of the old goal) moved 0.05–`max_shift_m` in any direction and the object turned
    up to ±`max_turn_deg` about it, the goal moving with it (the sim suite's pushes, sim/generate.py).  Most of
    the suite's time beyond twice the floor is spent in these corrections (backing off for room, re-aiming)."""
    rng = np.random.default_rng(seed)
    starts = {}
    for k in range(count):
        shift, direction = rng.uniform(0.05, max_shift_m), rng.uniform(0.0, 2.0 * math.pi)
        turn = math.radians(rng.uniform(-max_turn_deg, max_turn_deg))
        centre_x, centre_y = OBJECT_DISTANCE_M + shift * math.cos(direction), shift * math.sin(direction)
        new_goal = Pose2D(centre_x - OBJECT_DISTANCE_M * math.cos(turn), centre_y - OBJECT_DISTANCE_M * math.sin(turn),
                          turn)
        starts[f"pushed{k:02d}"] = GOAL.relative_to(new_goal)
    return starts


# The groups of starts, by the prefix of their names: (key in --json, heading in the tables, prefix).
START_GROUPS: tuple[tuple[str, str, str], ...] = (
    ("shipped", "shipped starts", "start_"),
    ("random", "random spread", "random"),
    ("pushed", "pushed", "pushed"),
    ("paper_cases", "paper cases", "paper_case"),
)


@dataclass(frozen=True)
class BenchConditions:
    rate_hz: float = 30.0
    delay_periods: int = 2
    motor_time_constant_s: float = 0.05
    wheel_accel_max: float = 2.0  # the simulated motors' own bound (sim/config/defaults.toml)
    # σ near the object; it grows with the square of the distance to the object beyond `object_distance`.
    sigma_xy_m: float = 0.002
    sigma_theta_rad: float = math.radians(0.05)
    duration_s: float = 60.0
    substeps: int = 5

    @property
    def motion_delay_s(self) -> float:
        """From a command to the wheels following it: the periods in flight and the motors' lag."""
        return self.delay_periods / self.rate_hz + self.motor_time_constant_s


@dataclass(frozen=True)
class ParkingResult:
    law: str
    start: str
    reference_s: float
    park_s: float | None
    stopped_s: float
    final_xy_mm: float
    final_heading_deg: float
    worst_object_bearing_deg: float
    path_m: float
    v_sign_changes: int
    z0_z1_rise: float  # max over the run of |z0|+|z1| minus its initial value (≤ 0: never rose)
    within_5cm_s: float | None  # first time within 5 cm of the goal (where Nav2's docking stops)

    @property
    def ratio(self) -> float | None:
        return None if self.park_s is None else self.park_s / self.reference_s

    def row(self) -> dict[str, Any]:
        return {**self.__dict__, "ratio_to_reference": self.ratio}


LAWS = ("timed", "practical", "paper", "park_kuipers_nav2", "park_kuipers_ours")


def make_law(name: str, conditions: BenchConditions, view: bool = True) -> tuple[Controller, VelocityLimits]:
    """The law and the limits the simulated robot applies to it (the strict law has none of its own)."""
    ours = VelocityLimits(OUR_LIMITS.v_max, OUR_LIMITS.omega_max)
    if name == "timed":
        return TimedController(TimedParameters(view=view, backoff=view, noise_xy=conditions.sigma_xy_m,
                                               noise_theta=conditions.sigma_theta_rad,
                                               motion_delay_s=conditions.motion_delay_s)), ours
    if name == "practical":
        return PracticalController(PracticalParameters(v_max=ours.v_max, omega_max=ours.omega_max, backoff=view,
                                                       noise_xy=conditions.sigma_xy_m,
                                                       noise_theta=conditions.sigma_theta_rad,
                                                       motion_delay_s=conditions.motion_delay_s)), ours
    if name == "paper":
        return strict_paper_controller(limits=ours), ours
    if name == "park_kuipers_nav2":
        return NavDockingController(ParkKuipersParameters(v_max=NAV2_DOCKING_V_MAX, omega_max=ours.omega_max)), ours
    if name == "park_kuipers_ours":
        return NavDockingController(ParkKuipersParameters(v_max=ours.v_max, omega_max=ours.omega_max)), ours
    raise KeyError(f"unknown law {name!r}; known: {LAWS}")


def simulate_parking(
    controller: Controller,
    limits: VelocityLimits,
    start: Pose2D,
    goal: Pose2D = GOAL,
    conditions: BenchConditions = BenchConditions(),
    seed: int = 0,
    object_distance: float = OBJECT_DISTANCE_M,
    on_step: Callable[[float, Pose2D, Command], None] | None = None,
    camera: bool = True,
) -> dict[str, Any]:
    """One closed-loop run; returns the measured quantities (see ParkingResult).  `camera`: the pose comes
    from a camera on the object, its σ growing with the distance to it; False (the paper's cases): σ stays
    the same everywhere (there is no object to see, and from 7-11 m a camera's σ of 57-108 mm would be
    beyond what the filter acts on, pose_filter.py's max_sigma_xy)."""
    c = conditions
    dt = 1.0 / c.rate_hz
    rng = np.random.default_rng(seed)
    controller.reset()
    pending = collections.deque([Command(0.0, 0.0)] * c.delay_periods)
    pose, v, omega = start, 0.0, 0.0
    sub = dt / c.substeps
    lag = min(1.0, sub / c.motor_time_constant_s) if c.motor_time_constant_s > 0 else 1.0
    steps = int(round(c.duration_s / dt))
    within = np.zeros(steps + 1, dtype=bool)
    last_motion = 0.0
    worst_bearing = 0.0
    path = 0.0
    signs: list[float] = []
    z_start = None
    z_max = 0.0
    within_5cm: float | None = None
    for k in range(steps):
        truth = relative_camera_pose(pose, goal)
        z = chained_state_from_pose(truth)
        size = abs(z.z0) + abs(z.z1)
        z_start = size if z_start is None else z_start
        z_max = max(z_max, size)
        if within_5cm is None and math.hypot(truth.t_x, truth.t_y) <= 0.05:
            within_5cm = k * dt
        within[k] = math.hypot(truth.t_x, truth.t_y) <= PARKED_XY_M and abs(math.degrees(truth.theta)) <= PARKED_HEADING_DEG
        worst_bearing = max(worst_bearing, abs(math.degrees(object_bearing(truth, object_distance))))
        # σ grows with the square of the distance to the object (a stereo-like depth error).
        to_object = math.hypot(truth.t_x + object_distance * math.cos(truth.theta), truth.t_y)
        growth = max(1.0, to_object / object_distance) ** 2 if camera else 1.0
        measured = RelativePose(truth.theta + rng.normal(0.0, c.sigma_theta_rad * math.sqrt(growth)),
                                truth.t_x + rng.normal(0.0, c.sigma_xy_m * growth),
                                truth.t_y + rng.normal(0.0, c.sigma_xy_m * growth))  # fmt: skip
        if getattr(controller, "accepts_covariance", False):
            variances = ((c.sigma_theta_rad * math.sqrt(growth)) ** 2, (c.sigma_xy_m * growth) ** 2,
                         (c.sigma_xy_m * growth) ** 2)
            covariance = tuple(float(v) for v in np.diag(variances).ravel())  # what the estimator reports
            command = limit_velocity(controller.step(measured, dt, covariance), limits)  # type: ignore[call-arg]
        else:
            command = limit_velocity(controller.step(measured, dt), limits)
        if abs(command.v) > 1e-3 or abs(command.omega) > 1e-3:
            last_motion = (k + 1) * dt
        if abs(command.v) > 1e-3:
            sign = math.copysign(1.0, command.v)
            if not signs or signs[-1] != sign:
                signs.append(sign)
        if on_step is not None:
            on_step(k * dt, pose, command)
        pending.append(command)
        acting = pending.popleft()
        for _ in range(c.substeps):
            dv = (acting.v - v) * lag
            dw = (acting.omega - omega) * lag
            dv = max(-c.wheel_accel_max * sub, min(c.wheel_accel_max * sub, dv))
            v, omega = v + dv, omega + dw
            pose = integrate_unicycle(pose, Command(v, omega), sub)
            path += abs(v) * sub
    truth = relative_camera_pose(pose, goal)
    within[steps] = math.hypot(truth.t_x, truth.t_y) <= PARKED_XY_M and abs(math.degrees(truth.theta)) <= PARKED_HEADING_DEG
    park_s = None
    if within[-1]:
        outside = np.flatnonzero(~within)
        park_s = 0.0 if outside.size == 0 else float((outside[-1] + 1) * dt)
    return {
        "park_s": park_s,
        "stopped_s": last_motion,
        "final_xy_mm": 1e3 * math.hypot(truth.t_x, truth.t_y),
        "final_heading_deg": abs(math.degrees(truth.theta)),
        "worst_object_bearing_deg": worst_bearing,
        "path_m": path,
        "v_sign_changes": max(0, len(signs) - 1),
        "z0_z1_rise": z_max - (z_start or 0.0),
        "within_5cm_s": within_5cm,
    }


def run_bench(
    laws: Sequence[str] = LAWS,
    random_count: int = 40,
    conditions: BenchConditions = BenchConditions(),
    seed: int = 0,
    include_paper_cases: bool = True,
    pushed_count: int = 0,
) -> list[ParkingResult]:
    """Every law on the shipped starts, the paper's cases (no camera: no view constraint), the spread and the
    pushed starts."""
    runs: list[tuple[str, Pose2D, Pose2D, bool]] = [(name, start, GOAL, True) for name, start in SHIPPED_STARTS.items()]
    runs += [(name, start, GOAL, True) for name, start in random_starts(random_count, seed).items()]
    runs += [(name, start, GOAL, True) for name, start in pushed_starts(pushed_count, seed).items()]
    if include_paper_cases:
        runs += [(name, start, goal, False) for name, (start, goal) in _paper_case_starts().items()]
    results = []
    for k, (start_name, start, goal, view) in enumerate(runs):
        reference = turn_drive_turn(start, goal, OUR_LIMITS).total_s
        for law in laws:
            controller, limits = make_law(law, conditions, view)
            duration = conditions.duration_s if view else max(conditions.duration_s, 120.0)
            cond = BenchConditions(**{**conditions.__dict__, "duration_s": duration})
            measured = simulate_parking(controller, limits, start, goal, cond, seed=seed * 1000 + k,
                                        object_distance=OBJECT_DISTANCE_M, camera=view)
            results.append(ParkingResult(law, start_name, reference, **measured))
    return results


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarise(results: Sequence[ParkingResult], prefix: str = "") -> dict[str, dict[str, Any]]:
    """Per law, over the starts whose name begins with `prefix`: success, p50/p90 time and ratio."""
    table: dict[str, dict[str, Any]] = {}
    for law in dict.fromkeys(r.law for r in results):
        rows = [r for r in results if r.law == law and r.start.startswith(prefix)]
        parked = [r for r in rows if r.park_s is not None]
        in_view = [r for r in rows if r.worst_object_bearing_deg <= CAMERA_HALF_FOV_DEG]
        table[law] = {
            "runs": len(rows),
            "parked_1cm_0.5deg": len(parked),
            "object_in_view_throughout": len(in_view),
            "park_p50_s": _percentile([r.park_s for r in parked if r.park_s is not None], 50),
            "park_p90_s": _percentile([r.park_s for r in parked if r.park_s is not None], 90),
            "ratio_p50": _percentile([r.ratio for r in parked if r.ratio is not None], 50),
            "ratio_p90": _percentile([r.ratio for r in parked if r.ratio is not None], 90),
            "stopped_p50_s": _percentile([r.stopped_s for r in rows], 50),
            "stopped_p90_s": _percentile([r.stopped_s for r in rows], 90),
            "within_5cm_p50_s": _percentile([r.within_5cm_s for r in rows if r.within_5cm_s is not None], 50),
            "within_5cm_p90_s": _percentile([r.within_5cm_s for r in rows if r.within_5cm_s is not None], 90),
            "final_xy_mm_max": max((r.final_xy_mm for r in rows), default=None),
            "final_heading_deg_max": max((r.final_heading_deg for r in rows), default=None),
            "worst_bearing_deg_max": max((r.worst_object_bearing_deg for r in rows), default=None),
            "reference_p50_s": _percentile([r.reference_s for r in rows], 50),
        }
    return table


def _cell(value: float | None, spec: str = ".1f") -> str:
    return "—" if value is None else format(value, spec)


def markdown_report(results: Sequence[ParkingResult]) -> str:
    """Per-start table (time to park and ratio to the floor) and one summary table per group of starts."""
    laws = list(dict.fromkeys(r.law for r in results))
    starts = list(dict.fromkeys(r.start for r in results))
    by_key = {(r.law, r.start): r for r in results}
    lines = ["time to park [s] (ratio to turn–drive–turn); Park–Kuipers: time it stopped, final error",
             "", "| start | floor [s] | " + " | ".join(laws) + " |", "|---|---|" + "---|" * len(laws)]
    for start in starts:
        cells = []
        for law in laws:
            r = by_key[(law, start)]
            if r.park_s is None:
                cells.append(f"stopped {r.stopped_s:.1f}, {r.final_xy_mm:.0f} mm")
            else:
                cells.append(f"{r.park_s:.1f} ({r.ratio:.2f})")
        lines.append(f"| {start} | {by_key[(laws[0], start)].reference_s:.1f} | " + " | ".join(cells) + " |")
    for _, group, prefix in START_GROUPS:
        table = summarise(results, prefix)
        if not any(row["runs"] for row in table.values()):
            continue
        lines += ["", f"**{group}**", "",
                  "| law | parked 1 cm/0.5° | object in view | park p50 [s] | park p90 [s] | ratio p50 | ratio p90 "
                  "| stopped p50 [s] | stopped p90 [s] | within 5 cm p50 [s] | within 5 cm p90 [s] "
                  "| worst final xy [mm] | worst final heading [°] | worst object bearing [°] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for law, row in table.items():
            lines.append(
                f"| {law} | {row['parked_1cm_0.5deg']}/{row['runs']} | {row['object_in_view_throughout']}/{row['runs']} "
                f"| {_cell(row['park_p50_s'])} | {_cell(row['park_p90_s'])} | {_cell(row['ratio_p50'], '.2f')} "
                f"| {_cell(row['ratio_p90'], '.2f')} | {_cell(row['stopped_p50_s'])} | {_cell(row['stopped_p90_s'])} "
                f"| {_cell(row['within_5cm_p50_s'])} | {_cell(row['within_5cm_p90_s'])} "
                f"| {_cell(row['final_xy_mm_max'])} | {_cell(row['final_heading_deg_max'], '.2f')} "
                f"| {_cell(row['worst_bearing_deg_max'])} |")
    return "\n".join(lines)


_FIGURE_LAWS = {"timed": "tab:orange", "practical": "tab:green", "paper": "tab:blue",
                "park_kuipers_nav2": "tab:purple", "park_kuipers_ours": "tab:pink"}


def write_figures(results: Sequence[ParkingResult], out_dir: Any, conditions: BenchConditions = BenchConditions(),
                  trajectory_starts: Sequence[str] = ("start_left", "start_right", "random05")) -> list[Any]:
    """time_vs_reference.png (every law's time against the floor) and trajectories.png (top views)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(7.5, 6))
    top = 0.0
    for law, colour in _FIGURE_LAWS.items():
        rows = [r for r in results if r.law == law and not r.start.startswith("paper_case")]
        if not rows:
            continue
        parked = [(r.reference_s, r.park_s) for r in rows if r.park_s is not None]
        if parked:
            ax.scatter([x for x, _ in parked], [y for _, y in parked], s=16, color=colour,
                       label=f"{law}: parked 1 cm/0.5° ({len(parked)}/{len(rows)})")
        stopped = [r for r in rows if r.park_s is None]
        if stopped:
            ax.scatter([r.reference_s for r in stopped], [r.stopped_s for r in stopped], s=16, facecolors="none",
                       edgecolors=colour, label=f"{law}: stopped short ({len(stopped)}/{len(rows)}; time it stopped)")
        top = max([top] + [r.park_s or r.stopped_s for r in rows])
    span = np.array([0.0, max(top, 1.0)])
    ax.plot(span, span, "k-", lw=0.8, label="= turn–drive–turn")
    ax.plot(span, 2 * span, "k--", lw=0.8, label="2 × turn–drive–turn")
    ax.set_xlim(0, max(r.reference_s for r in results if not r.start.startswith("paper_case")) * 1.05)
    ax.set_ylim(0, min(top, 70.0) * 1.05)
    ax.set_xlabel("turn–drive–turn time at v ≤ 0.4 m/s, ω ≤ 0.8 rad/s, 1 m/s², 2 rad/s² [s]")
    ax.set_ylabel("time to park (filled) / to stop (open) [s]")
    ax.set_title(f"shipped starts and the random spread, {conditions.rate_hz:g} Hz, "
                 f"{conditions.delay_periods} periods of delay, pose noise", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    written.append(out / "time_vs_reference.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    every = {**SHIPPED_STARTS, **random_starts(max(40, 1))}
    names = [name for name in trajectory_starts if name in every]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        for law in ("timed", "practical", "park_kuipers_ours"):
            controller, limits = make_law(law, conditions)
            path: list[tuple[float, float]] = []

            def record(t: float, pose: Pose2D, command: Command, path: list[tuple[float, float]] = path) -> None:
                path.append((pose.x, pose.y))

            simulate_parking(controller, limits, every[name], GOAL, conditions, on_step=record)
            ax.plot(*zip(*path), color=_FIGURE_LAWS[law], label=law, lw=1.4)
        ax.plot([0.0, OBJECT_DISTANCE_M], [0.0, 0.0], "k:", lw=0.8)
        ax.plot([OBJECT_DISTANCE_M], [0.0], "ks", ms=6, label="object (1.5 m beyond the goal)")
        ax.plot([0.0], [0.0], "k+", ms=12, mew=2, label="goal (facing +x)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name, fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("x along the goal's axis [m]")
    axes[0][0].set_ylabel("y [m]")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    written.append(out / "trajectories.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written
