"""The paper's simulation study: acceptance with ideal feedback, the metrics, and `objservo paper-cases`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from components import cli
from components.controller.base import VelocityLimits
from components.controller.paper_cases import (
    CONTROLLER_LABELS,
    PAPER_CASES,
    PaperCase,
    PoseNoise,
    Run,
    make_controller,
    markdown_table,
    run_metrics,
    run_study,
    simulate,
)
from interfaces.frames import Pose2D

REQUIRED_KEYS = {
    "case",
    "controller",
    "final_position_error_m",
    "final_heading_error_deg",
    "path_length_m",
    "control_effort",
    "converge_time_s",
    "max_z0_plus_z1",
    "v_sign_changes",
}


def test_cases_are_the_papers_table() -> None:
    assert [(c.initial, c.target) for c in PAPER_CASES] == [
        ((0, 0, math.pi / 6), (5, 5, 0)),
        ((0, 0, math.pi / 4), (5, 5, 0)),
        ((5, 5, math.pi / 6), (16, 6, math.pi / 6)),
        ((5, 5, 0), (16, 6, math.pi / 6)),
    ]
    assert [c.limits for c in PAPER_CASES] == [VelocityLimits()] * 2 + [VelocityLimits(1.0, 1.0)] * 2


@pytest.mark.parametrize("case", PAPER_CASES, ids=lambda c: f"case{c.number}")
@pytest.mark.parametrize("name", ["paper", "paper_practical", "reconstruction"])
def test_paper_practical_and_reconstruction_park_with_ideal_feedback(case: PaperCase, name: str) -> None:
    run = simulate(case, make_controller(name, case, None), dt=0.01, duration=120.0)
    metrics = run_metrics(run)
    assert metrics["final_position_error_m"] < 1e-3
    assert metrics["final_heading_error_deg"] < 0.05
    assert metrics["converge_time_s"] is not None
    if case.limits.v_max < math.inf:
        assert np.max(np.abs(run.commands[:, 0])) <= 1.0 + 1e-12
        assert np.max(np.abs(run.commands[:, 1])) <= 1.0 + 1e-12


@pytest.mark.parametrize("case", PAPER_CASES, ids=lambda c: f"case{c.number}")
def test_park_kuipers_stops_where_nav2_would(case: PaperCase) -> None:
    metrics = run_metrics(simulate(case, make_controller("park_kuipers", case, None), dt=0.01, duration=40.0))
    # Reported as it is: within Nav2's 5 cm docking threshold, heading whatever it was then.
    assert 0.0 < metrics["final_position_error_m"] < 0.05
    assert math.isfinite(metrics["final_heading_error_deg"])
    assert metrics["final_mode"] == "parked"


def test_the_papers_controller_keeps_closer_to_the_singularity_line_than_the_reconstruction() -> None:
    # The paper's claims, where they hold with this reconstruction (cases 2 and 4; see the README):
    # |z0|+|z1| never rises above its start under Algorithm 1 while the reconstruction's rises
    # first, and Algorithm 1's path is shorter.
    for case in (PAPER_CASES[1], PAPER_CASES[3]):
        paper = run_metrics(simulate(case, make_controller("paper", case, None), 0.02, 60.0))
        recon = run_metrics(simulate(case, make_controller("reconstruction", case, None), 0.02, 60.0))
        start = simulate(case, make_controller("paper", case, None), 0.02, 0.02).z[0]
        assert paper["max_z0_plus_z1"] == pytest.approx(abs(start[0]) + abs(start[1]))
        assert recon["max_z0_plus_z1"] > paper["max_z0_plus_z1"] + 0.05
        assert paper["path_length_m"] < recon["path_length_m"]


def _synthetic_run(errors_xy: list[float], errors_deg: list[float], v: list[float]) -> Run:
    target = Pose2D(0.0, 0.0, 0.0)
    case = PaperCase(9, Pose2D(1.0, 0.0, 0.0), target, VelocityLimits())
    n = len(errors_xy)
    poses = np.column_stack([errors_xy, np.zeros(n), np.radians(errors_deg)])
    commands = np.column_stack([v, np.zeros(n - 1)])
    return Run(case, "paper", 1.0, np.arange(n, dtype=float), poses, np.zeros((n, 3)), commands, ["x"] * (n - 1))


def test_converge_time_is_the_start_of_the_final_stay_within_tolerance() -> None:
    run = _synthetic_run([1.0, 0.005, 0.02, 0.004, 0.003], [0.0, 0.1, 0.1, 0.4, 0.2], [0.1, -0.1, 0.0005, 0.1])
    metrics = run_metrics(run)
    assert metrics["converge_time_s"] == 3.0
    assert metrics["v_sign_changes"] == 2  # +, −, (deadband), + : two flips
    assert metrics["path_length_m"] == pytest.approx(0.3005)
    never = run_metrics(_synthetic_run([1.0, 0.0, 0.02], [0.0, 0.0, 0.0], [0.0, 0.0]))
    assert never["converge_time_s"] is None
    heading = run_metrics(_synthetic_run([1.0, 0.0, 0.0], [0.0, 0.0, 0.6], [0.0, 0.0]))
    assert heading["converge_time_s"] is None


def test_saturation_choice_changes_the_case3_path_but_not_the_limits() -> None:
    case = PAPER_CASES[2]
    lengths = {}
    for saturation in ("scale", "clip"):
        run = simulate(case, make_controller("paper", case, None), 0.02, 40.0, saturation=saturation)
        assert np.max(np.abs(run.commands)) <= 1.0 + 1e-12
        lengths[saturation] = run_metrics(run)["path_length_m"]
    assert lengths["clip"] < lengths["scale"] - 0.2


def test_noise_is_seeded_and_the_same_for_every_controller() -> None:
    case = PAPER_CASES[2]
    a = simulate(case, make_controller("paper_practical", case, PoseNoise()), 1 / 30, 5.0, PoseNoise(), seed=4)
    b = simulate(case, make_controller("paper_practical", case, PoseNoise()), 1 / 30, 5.0, PoseNoise(), seed=4)
    c = simulate(case, make_controller("paper_practical", case, PoseNoise()), 1 / 30, 5.0, PoseNoise(), seed=5)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.array_equal(a.poses, c.poses)


def test_paper_cases_command_writes_summary_and_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    assert cli.main(["paper-cases", "--out", str(out), "--dt", "0.05", "--duration", "8", "--noise"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["cases"]
    assert len(rows) == 4 * len(CONTROLLER_LABELS)
    assert {(row["case"], row["controller"]) for row in rows} == {
        (case, name) for case in (1, 2, 3, 4) for name in CONTROLLER_LABELS
    }
    for row in rows:
        assert REQUIRED_KEYS <= set(row)
    assert summary["settings"]["dt_s"] == 0.05 and summary["settings"]["noise"] is not None
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"case{n}_{kind}.png" for n in (1, 2, 3, 4) for kind in ("trajectory", "velocity", "z0z1"))
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert printed.startswith("| case | controller |")
    assert sum(line.startswith("|") for line in printed.splitlines()) == len(rows) + 2  # header, separator, rows
    assert "Marchand–Alamir (reconstruction)" in printed


def test_markdown_table_marks_never_converged() -> None:
    rows = [run_metrics(r) for r in run_study(dt=0.05, duration=1.0, controllers=["paper"], cases=PAPER_CASES[:1])]
    assert "| never |" in markdown_table(rows)
