"""The verdict of `objservo same-frames` over several recordings (components/closed_loop/same_frames.py).

The recordings here are made-up paired errors whose truth is known by construction: equal, shifted by a
millimetre, or two draws of one distribution."""

from __future__ import annotations

import numpy as np

from components.closed_loop.same_frames import compare_scenarios, quantile_differences


def paired(loop_mm: np.ndarray, full_mm: np.ndarray) -> np.ndarray:
    """Rows (loop mm, full mm, loop °, full °): the heading errors a hundredth of the position's."""
    return np.column_stack((loop_mm, full_mm, loop_mm / 100.0, full_mm / 100.0))


def recording(name: str, errors: np.ndarray) -> dict[str, object]:
    return {"recording": f"runs/r/{name}/run.mcap", "compared": len(errors), "paired_errors": errors}


def test_the_same_errors_are_the_same_at_every_quantile() -> None:
    rng = np.random.default_rng(1)
    errors = np.abs(rng.normal(0.0, 2.0, 400))
    for key, d in quantile_differences([paired(errors, errors)]).items():
        assert d["difference"] == d["low"] == d["high"] == 0.0 and d["verdict"] == "same", key


def test_a_millimetre_worse_on_every_frame_is_worse_and_better_is_better() -> None:
    rng = np.random.default_rng(2)
    full = np.abs(rng.normal(0.0, 2.0, 400))
    worse = quantile_differences([paired(full + 1.0, full)])
    better = quantile_differences([paired(full, full + 1.0)])
    for key in ("position_mm_p50", "position_mm_p99", "heading_deg_p50", "heading_deg_p99"):
        assert worse[key]["verdict"] == "worse" and worse[key]["low"] > 0.0, worse[key]
        assert better[key]["verdict"] == "better" and better[key]["high"] < 0.0, better[key]
    assert abs(worse["position_mm_p50"]["difference"] - 1.0) < 1e-9


def test_two_draws_of_one_distribution_are_mostly_the_same_and_the_interval_holds_the_truth() -> None:
    """The interval is a 95 % one: over independent pairs of draws it holds zero (the truth) most times."""
    rng = np.random.default_rng(3)
    held = 0
    for _ in range(40):
        a, b = np.abs(rng.normal(0.0, 2.0, (2, 300)))
        d = quantile_differences([paired(a, b)], resamples=400, block=1)["position_mm_p50"]
        held += d["low"] <= 0.0 <= d["high"]
    assert held >= 34, held  # 95 % of 40 is 38; a bootstrap interval is a little narrow at n = 300


def test_correlated_frames_widen_the_interval() -> None:
    """Blocks: a frame's error repeats in its neighbours (a slowly changing view); treating 300 frames that
    are 10 independent values as 300 would claim a difference the data cannot show."""
    rng = np.random.default_rng(4)
    a, b = (np.repeat(np.abs(rng.normal(0.0, 2.0, 10)), 30) for _ in range(2))
    frame_wise = quantile_differences([paired(a, b)], block=1)["position_mm_p50"]
    blocked = quantile_differences([paired(a, b)], block=30)["position_mm_p50"]
    assert blocked["high"] - blocked["low"] > 1.5 * (frame_wise["high"] - frame_wise["low"])


def test_recordings_pool_by_scenario_and_no_frame_is_no_evidence() -> None:
    rng = np.random.default_rng(5)
    full = np.abs(rng.normal(0.0, 2.0, 200))
    verdicts = compare_scenarios([recording("start_left", paired(full, full)),
                                  recording("start_left", paired(full + 2.0, full)),
                                  recording("object_hidden", np.zeros((0, 4)))])
    assert verdicts["start_left"]["recordings"] == 2 and verdicts["start_left"]["frames"] == 400
    assert not verdicts["start_left"]["no_worse"]  # the second recording is 2 mm worse on every frame
    assert verdicts["object_hidden"] == {"recordings": 1, "frames": 0, "quantiles": {}, "no_worse": False}
