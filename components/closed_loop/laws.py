"""The laws a closed-loop run (`objservo sim --law`, `objservo sim-suite --law`) can give its controller.

Cheap to import: the commands' argument parsers take their choices from here.
"""

from __future__ import annotations

# The simulated robot's camera-to-wheel delay (frame, matcher, estimator, controller, CAN, motor lag) for the
# filtered laws' motion prediction; the practical law's heading noise as its README explains.
LAW_TUNING = {"practical": "[practical]\nmotion_delay_s = 0.15\nnoise_theta = 0.0017453\n",
              "timed": "[timed]\nmotion_delay_s = 0.15\n"}

# What `--law` takes: the controller's laws, and park_kuipers_ours, Nav2's docking law held to the timed law's
# velocity limits (its own config's [limits] are 0.5 m/s and 1 rad/s), which is "the same limits" of a
# time-to-park comparison.
# The timed law's defaults (components/controller/timed.py TimedParameters; a test holds them equal): the harness
# does not import the components it runs.
TIMED_V_MAX_M_S = 0.4
TIMED_OMEGA_MAX_RAD_S = 0.8
CLOSED_LOOP_LAWS = ("timed", "practical", "paper", "park_kuipers", "park_kuipers_ours", "reconstruction")


def controller_law_config(law: str) -> str:
    """controller.toml's law and tuning lines for a `--law` of CLOSED_LOOP_LAWS."""
    if law not in CLOSED_LOOP_LAWS:
        raise ValueError(f"unknown law {law!r}; known: {', '.join(CLOSED_LOOP_LAWS)}")
    if law == "park_kuipers_ours":
        return f'law = "park_kuipers"\n[limits]\nv_max_m_s = {TIMED_V_MAX_M_S}\nomega_max_rad_s = {TIMED_OMEGA_MAX_RAD_S}\n'
    return f'law = "{law}"\n' + LAW_TUNING.get(law, "")
