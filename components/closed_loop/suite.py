"""`objservo sim-suite --seeds N [--jobs J] [--law L ...] --out DIR`: random scenarios, end to end, side by side.

For each seed, sim/generate.py writes a scenario (DIR/scenarios/suite_seed_<seed>.toml: its
docstring says what varies and how it keeps the scenario parkable).  Each law runs each
scenario through `objservo sim` (every component its own process; each run re-executes in
its own network namespace when the host has no vcan0, so runs in parallel cannot meet),
`--jobs` at a time, into DIR/<law>/seed_<seed>/.  The scores come from each run's
summary.json (ground truth, components/closed_loop/scoring.py).  DIR/summary.json holds every
run and the aggregate per law; the table is printed and written to DIR/table.md.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from components.closed_loop.run import objservo_command

LAW_LABELS = {"timed": "timed (default)", "practical": "paper, practical", "paper": "paper, Algorithm 1 (strict)",
              "park_kuipers": "Park–Kuipers (Nav2 docking, 0.5 m/s, 1 rad/s)",
              "park_kuipers_ours": "Park–Kuipers at 0.4 m/s, 0.8 rad/s", "reconstruction": "Marchand–Alamir (reconstruction)"}


@dataclass(frozen=True)
class SuiteOptions:
    seeds: list[int]
    out: Path
    laws: list[str]
    jobs: int = 1
    report_only: bool = False  # only re-read DIR/<law>/seed_<n>/summary.json and write the table
    record: bool = False  # each run recorded without its images (objservo sim --no-images)
    rescore: bool = False  # with report_only: fill in the metrics a run's scorer lacked from its recording
    position_m: float = 0.01
    heading_deg: float = 0.5


def write_scenarios(seeds: list[int], folder: Path) -> dict[int, Path]:
    from sim.generate import check_scenario, random_scenario, scenario_toml

    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for seed in seeds:
        tables = random_scenario(seed)
        check_scenario(tables)
        path = folder / f"{tables['scenario']['name']}.toml"
        path.write_text(scenario_toml(tables))
        paths[seed] = path
    return paths


_RUNNING: set[subprocess.Popen] = set()  # the runs under way, each its own session


def _stop_running() -> None:
    for process in list(_RUNNING):
        try:
            os.killpg(process.pid, signal.SIGTERM)  # the run's launcher stops its components
        except ProcessLookupError:
            pass


def run_one(scenario: Path, out: Path, law: str, wall_limit_s: float, *, record: bool = False) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    recording = ["--no-images"] if record else ["--no-record"]
    started = time.monotonic()
    # Its own session: on a timeout the whole run (the re-executed `objservo sim` in its namespace, and
    # the launcher it runs) is stopped, not only the first process.
    with open(out / "sim.log", "w") as log:
        process = subprocess.Popen([*objservo_command(), "sim", str(scenario), "--out", str(out), "--law", law, *recording],
                                   stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        _RUNNING.add(process)
        try:
            returncode: int | str = process.wait(timeout=wall_limit_s)
        except subprocess.TimeoutExpired:
            returncode = "timeout"
            os.killpg(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        finally:
            _RUNNING.discard(process)
    summary_file = out / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    summary["_returncode"] = returncode
    summary["_wall_s"] = time.monotonic() - started
    return summary


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def run_record(seed: int, summary: dict[str, Any], options: SuiteOptions) -> dict[str, Any]:
    acted = summary.get("acted_on_error") or {}
    near = summary.get("acted_on_error_near_goal") or {}
    still = summary.get("acted_on_error_object_still") or {}
    position, heading = summary.get("final_position_error_m"), summary.get("final_heading_error_deg")
    success = bool(summary.get("converged") and position is not None and heading is not None
                   and position <= options.position_m and heading <= options.heading_deg)
    reason = summary.get("failure_reason")
    if "converged" not in summary:
        reason = f"no summary (objservo sim exit {summary.get('_returncode')})"
    parked, since = summary.get("time_to_park_s"), summary.get("last_object_motion_s") or 0.0
    return {"seed": seed, "success": success, "time_to_park_s": summary.get("time_to_park_s"),
            "park_after_last_move_s": None if parked is None else parked - since,
            "rest_after_last_move_s": None if summary.get("time_to_rest_s") is None else summary["time_to_rest_s"] - since,
            # At rest within 5 cm of the goal at the end: what Nav2's docking calls docked.
            "docked": bool(position is not None and position <= 0.05 and summary.get("time_to_rest_s") is not None),
            "reference_time_s": summary.get("reference_time_s"),
            "park_over_reference": summary.get("time_to_park_over_reference"),
            "park_over_reference_after_event": summary.get("time_to_park_over_reference_after_event"),
            "final_position_mm": None if position is None else 1e3 * position,
            "final_heading_deg": heading,
            "acted_position_mm_p99": acted.get("position_mm_p99"), "acted_position_mm_max": acted.get("position_mm_max"),
            "acted_heading_deg_p99": acted.get("heading_deg_p99"), "acted_heading_deg_max": acted.get("heading_deg_max"),
            "acted_near_position_mm_p99": near.get("position_mm_p99"),
            "acted_near_position_mm_max": near.get("position_mm_max"),
            "acted_near_heading_deg_p99": near.get("heading_deg_p99"),
            "acted_near_heading_deg_max": near.get("heading_deg_max"),
            "acted_still_position_mm_p99": still.get("position_mm_p99"),
            "acted_still_position_mm_max": still.get("position_mm_max"),
            "acted_still_heading_deg_p99": still.get("heading_deg_p99"),
            "acted_still_heading_deg_max": still.get("heading_deg_max"),
            "estimate_position_mm_p99": (summary.get("estimate_error") or {}).get("position_mm_p99"),
            "estimate_position_mm_max": (summary.get("estimate_error") or {}).get("position_mm_max"),
            "mode_changes": summary.get("mode_changes"),
            "mode_changes_outside_events": summary.get("mode_changes_outside_events"),
            "object_in_view_fraction": summary.get("object_in_view_fraction"),
            "object_out_of_view_s": summary.get("object_out_of_view_s"),
            "object_out_of_view_unsearched_s": summary.get("object_out_of_view_unsearched_s"),
            "searches": summary.get("searches"), "failure_reason": None if success else reason,
            "returncode": summary.get("_returncode"), "wall_s": summary.get("_wall_s")}


def aggregate(records: list[dict[str, Any]]) -> dict[str, Any]:
    def values(key: str, only_success: bool = False) -> list[float]:
        return [r[key] for r in records if r[key] is not None and (r["success"] or not only_success)]

    parks = values("time_to_park_s", True)
    after_move = values("park_after_last_move_s", True)
    ratios = values("park_over_reference", True)
    after_event = values("park_over_reference_after_event", True)
    rests = [r["rest_after_last_move_s"] for r in records if r.get("docked") and r["rest_after_last_move_s"] is not None]
    return {
        "runs": len(records),
        "success_rate": sum(r["success"] for r in records) / len(records) if records else None,
        "time_to_park_s_p50": _percentile(parks, 50), "time_to_park_s_p90": _percentile(parks, 90),
        "park_after_last_move_s_p50": _percentile(after_move, 50),
        "park_after_last_move_s_p90": _percentile(after_move, 90),
        "park_over_reference_p50": _percentile(ratios, 50), "park_over_reference_p90": _percentile(ratios, 90),
        "park_over_reference_after_event_p50": _percentile(after_event, 50),
        "park_over_reference_after_event_p90": _percentile(after_event, 90),
        "docked_runs": sum(1 for r in records if r.get("docked")),
        "rest_after_last_move_s_p50": _percentile(rests, 50), "rest_after_last_move_s_p90": _percentile(rests, 90),
        "final_position_mm_max": max(values("final_position_mm"), default=None),
        "final_heading_deg_max": max(values("final_heading_deg"), default=None),
        "acted_position_mm_p99_worst_run": max(values("acted_position_mm_p99"), default=None),
        "acted_position_mm_max": max(values("acted_position_mm_max"), default=None),
        "acted_heading_deg_p99_worst_run": max(values("acted_heading_deg_p99"), default=None),
        "acted_heading_deg_max": max(values("acted_heading_deg_max"), default=None),
        "acted_near_position_mm_p99_worst_run": max(values("acted_near_position_mm_p99"), default=None),
        "acted_near_position_mm_max": max(values("acted_near_position_mm_max"), default=None),
        "acted_near_heading_deg_p99_worst_run": max(values("acted_near_heading_deg_p99"), default=None),
        "acted_near_heading_deg_max": max(values("acted_near_heading_deg_max"), default=None),
        "acted_near_runs": len(values("acted_near_position_mm_max")),
        # The object standing (no move in the last second): how many runs meet the robust-parking issue's
        # bounds on the acted-on pose (p99 ≤ 10 mm / 0.3°, worst ≤ 30 mm / 1°).
        "acted_still_runs": len(values("acted_still_position_mm_p99")),
        "acted_still_position_mm_p99_worst_run": max(values("acted_still_position_mm_p99"), default=None),
        "acted_still_position_mm_max": max(values("acted_still_position_mm_max"), default=None),
        "acted_still_heading_deg_max": max(values("acted_still_heading_deg_max"), default=None),
        "acted_still_runs_p99_within": sum(1 for r in records if r["acted_still_position_mm_p99"] is not None
                                           and r["acted_still_position_mm_p99"] <= 10.0
                                           and r["acted_still_heading_deg_p99"] <= 0.3),
        "acted_still_runs_max_within": sum(1 for r in records if r["acted_still_position_mm_max"] is not None
                                           and r["acted_still_position_mm_max"] <= 30.0
                                           and r["acted_still_heading_deg_max"] <= 1.0),
        "estimate_position_mm_p99_worst_run": max(values("estimate_position_mm_p99"), default=None),
        "estimate_position_mm_max": max(values("estimate_position_mm_max"), default=None),
        "mode_changes_mean": float(np.mean(values("mode_changes"))) if values("mode_changes") else None,
        "mode_changes_outside_events_max": max(values("mode_changes_outside_events"), default=None),
        "object_in_view_fraction_min": min(values("object_in_view_fraction"), default=None),
        # Out of the camera's view (not hidden) in stretches without a search: the approach lost it.
        "object_out_of_view_scored_runs": len(values("object_out_of_view_unsearched_s")),
        "object_out_of_view_unsearched_runs": sum(1 for v in values("object_out_of_view_unsearched_s") if v > 0),
        "object_out_of_view_unsearched_s_max": max(values("object_out_of_view_unsearched_s"), default=None),
        "object_out_of_view_s_max": max(values("object_out_of_view_s"), default=None),
        "searches": int(sum(values("searches"))),
        "failures": [{"seed": r["seed"], "reason": r["failure_reason"]} for r in records if not r["success"]],
    }


def _fmt(value: Any, digits: int = 1) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}" if math.isfinite(value) else str(value)
    return str(value)


def markdown_table(per_law: dict[str, dict[str, Any]]) -> str:
    header = ("| law | runs | parked (1 cm, 0.5°) | time to park p50 / p90 [s] | "
              "after the object's last move p50 / p90 [s] | ÷ turn–drive–turn p50 / p90 | final error max [mm / °] | "
              "acted-on error p99 (worst run) / max [mm] | acted-on heading p99 / max [°] | "
              "within 0.5 m of the goal: acted-on p99 / max | raw estimate p99 (worst run) / max [mm] | "
              "mode changes mean / chatter max | object in view min | searches |")
    lines = [header, "|" + "---|" * 14]
    for law, a in per_law.items():
        lines.append(
            f"| {LAW_LABELS.get(law, law)} | {a['runs']} | {_fmt(100 * a['success_rate'] if a['success_rate'] is not None else None, 0)} % | "
            f"{_fmt(a['time_to_park_s_p50'])} / {_fmt(a['time_to_park_s_p90'])} | "
            f"{_fmt(a.get('park_after_last_move_s_p50'))} / {_fmt(a.get('park_after_last_move_s_p90'))} | "
            f"{_fmt(a.get('park_over_reference_p50'), 2)} / {_fmt(a.get('park_over_reference_p90'), 2)} | "
            f"{_fmt(a['final_position_mm_max'], 2)} / {_fmt(a['final_heading_deg_max'], 2)} | "
            f"{_fmt(a['acted_position_mm_p99_worst_run'])} / {_fmt(a['acted_position_mm_max'])} | "
            f"{_fmt(a['acted_heading_deg_p99_worst_run'], 2)} / {_fmt(a['acted_heading_deg_max'], 2)} | "
            f"{_fmt(a['acted_near_position_mm_p99_worst_run'])} / {_fmt(a['acted_near_position_mm_max'])} mm, "
            f"{_fmt(a['acted_near_heading_deg_p99_worst_run'], 2)} / {_fmt(a['acted_near_heading_deg_max'], 2)}° | "
            f"{_fmt(a['estimate_position_mm_p99_worst_run'])} / {_fmt(a['estimate_position_mm_max'])} | "
            f"{_fmt(a['mode_changes_mean'])} / "
            f"{_fmt(a['mode_changes_outside_events_max'], 0)} | {_fmt(a['object_in_view_fraction_min'], 2)} | "
            f"{a['searches']} |")
    lines.append("")
    for law, a in per_law.items():
        lines.append(f"- {LAW_LABELS.get(law, law)}, the object standing (no move in the last second): acted-on "
                     f"p99 ≤ 10 mm and ≤ 0.3° in {a.get('acted_still_runs_p99_within')} of "
                     f"{a.get('acted_still_runs')} runs, worst ≤ 30 mm and ≤ 1° in "
                     f"{a.get('acted_still_runs_max_within')} (worst run p99 "
                     f"{_fmt(a.get('acted_still_position_mm_p99_worst_run'))} mm, max "
                     f"{_fmt(a.get('acted_still_position_mm_max'))} mm / {_fmt(a.get('acted_still_heading_deg_max'), 2)}°); "
                     f"at rest within 5 cm (docked, as Nav2 counts it) in {a.get('docked_runs')} runs, "
                     f"after the object's last move p50 / p90 {_fmt(a.get('rest_after_last_move_s_p50'))} / "
                     f"{_fmt(a.get('rest_after_last_move_s_p90'))} s; ÷ turn–drive–turn from the object's last move "
                     f"or reappearance, whichever is later, p50 / p90 "
                     f"{_fmt(a.get('park_over_reference_after_event_p50'), 2)} / "
                     f"{_fmt(a.get('park_over_reference_after_event_p90'), 2)}"
                     + (f"; out of the camera's view (not hidden) without a search in "
                        f"{a['object_out_of_view_unsearched_runs']} of {a['object_out_of_view_scored_runs']} runs "
                        f"(longest {_fmt(a.get('object_out_of_view_unsearched_s_max'), 2)} s; with searches, "
                        f"{_fmt(a.get('object_out_of_view_s_max'), 2)} s)"
                        if a.get("object_out_of_view_scored_runs") else ""))
    failures = [(law, f) for law, a in per_law.items() for f in a["failures"]]
    if failures:
        lines.append("")
        lines += [f"- {LAW_LABELS.get(law, law)}, seed {f['seed']}: {f['reason']}" for law, f in failures]
    return "\n".join(lines)


def run_suite(options: SuiteOptions) -> int:
    scenarios = write_scenarios(options.seeds, options.out / "scenarios")
    from sim.scenario import load_scenario

    jobs = [(law, seed) for law in options.laws for seed in options.seeds]
    # Only against a hung run: the scorer ends each run by simulation time, and a loaded machine runs
    # the simulation slower than real time.
    limits = {seed: 8.0 * load_scenario(path).scenario.duration_s + 300.0 for seed, path in scenarios.items()}

    def work(job: tuple[str, int]) -> tuple[str, int, dict[str, Any]]:
        law, seed = job
        folder = options.out / law / f"seed_{seed}"
        if options.report_only:
            summary_file = folder / "summary.json"
            summary = json.loads(summary_file.read_text()) if summary_file.exists() else {"_returncode": "not run"}
            if options.rescore:
                from components.closed_loop.rescore import fill_in

                filled = fill_in(summary, folder)
                if filled is not summary:
                    summary_file.write_text(json.dumps(filled, indent=2) + "\n")
                summary = filled
        else:
            summary = run_one(scenarios[seed], folder, law, limits[seed], record=options.record)
        record = run_record(seed, summary, options)
        print(f"sim-suite: {law} seed {seed}: {'parked' if record['success'] else 'NOT parked'} "
              f"({_fmt(record['final_position_mm'], 2)} mm, {_fmt(record['final_heading_deg'], 2)}°"
              + ("" if record["success"] else f"; {record['failure_reason']}") + ")", flush=True)
        return law, seed, record

    def on_signal(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, on_signal)
    pool = ThreadPoolExecutor(max_workers=max(1, options.jobs))
    try:
        results = list(pool.map(work, jobs))
    finally:  # interrupted (Ctrl-C, SIGTERM): stop the runs under way, not only this process
        _stop_running()
        pool.shutdown(wait=False, cancel_futures=True)
        signal.signal(signal.SIGTERM, previous)
    per_law: dict[str, dict[str, Any]] = {}
    runs: dict[str, list[dict[str, Any]]] = {}
    for law in options.laws:
        runs[law] = [record for run_law, _, record in results if run_law == law]
        per_law[law] = aggregate(runs[law])
    table = markdown_table(per_law)
    (options.out / "table.md").write_text(table + "\n")
    (options.out / "summary.json").write_text(json.dumps(
        {"seeds": options.seeds, "tolerance": {"position_m": options.position_m, "heading_deg": options.heading_deg},
         "laws": per_law, "runs": runs}, indent=2) + "\n")
    print(table, flush=True)
    return 0 if all(a["success_rate"] == 1.0 for a in per_law.values()) else 1
