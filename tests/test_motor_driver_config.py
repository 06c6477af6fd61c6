"""The motor driver's TOML config: every value checked at start, errors naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from components.motor_driver.config import (
    DEFAULT_CONFIG_PATH,
    ConfigError,
    DriverConfig,
    load_config,
    parse_config,
)
from interfaces.odrive_can import AxisError


def test_the_shipped_default_file_states_exactly_the_built_in_defaults() -> None:
    assert load_config(DEFAULT_CONFIG_PATH) == DriverConfig()
    assert load_config() == DriverConfig()


def test_a_partial_file_overrides_only_its_keys(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text('robot_id = "r2"\n[can]\ninterface = "virtual"\nchannel = "bus7"\n'
                    '[geometry]\ngear_ratio = 9\n[can.options]\nreceive_own_messages = false\n')
    config = load_config(path)
    assert (config.robot_id, config.can.interface, config.can.channel) == ("r2", "virtual", "bus7")
    assert config.geometry.gear_ratio == 9.0 and config.geometry.wheel_radius_m == 0.08
    assert config.can.options == {"receive_own_messages": False}
    assert config.auto_clear_mask & AxisError.WATCHDOG_TIMER_EXPIRED
    assert not config.auto_clear_mask & AxisError.DRV_FAULT


@pytest.mark.parametrize(("document", "named"), [
    ({"geometry": {"wheel_radius_m": -0.05}}, "geometry.wheel_radius_m"),
    ({"geometry": {"track_width_m": float("nan")}}, "geometry.track_width_m"),
    ({"limits": {"max_linear_m_s": float("inf")}}, "limits.max_linear_m_s"),
    ({"limits": {"max_angular_rad_s": "fast"}}, "limits.max_angular_rad_s"),
    ({"axes": {"left_node_id": 64}}, "axes.left_node_id"),
    ({"axes": {"right_direction": 0}}, "axes.right_direction"),
    ({"axes": {"left_node_id": 3, "right_node_id": 3}}, "axes.right_node_id"),
    ({"axes": {"left_nodeid": 3}}, "left_nodeid"),
    ({"timing": {"command_rate_hz": 0}}, "timing.command_rate_hz"),
    ({"timing": {"command_timeout_s": 0.01}}, "timing.command_timeout_s"),
    ({"timing": {"retry_initial_s": 10.0}}, "timing.retry_max_s"),
    ({"timing": {"heartbeat_timeout_s": 0.05}}, "timing.heartbeat_timeout_s"),
    ({"can": {"interface": "socketcann"}}, "can.interface"),
    ({"can": {"channel": " "}}, "can.channel"),
    ({"can": {"bitrate": -1}}, "can.bitrate"),
    ({"can": {"options": {"channel": "x"}}}, "can.options"),
    ({"can": {"send_timeout_s": 5}}, "can.send_timeout_s"),
    ({"recovery": {"auto_clear_errors": ["WATCHDOG_TIMER_EXPIRED", "WATCHDOG"]}},
     "recovery.auto_clear_errors[1]"),
    ({"recovery": {"auto_clear_errors": ["ESTOP_REQUESTED"]}}, "recovery.auto_clear_errors[0]"),
    ({"robot_id": "robot/1"}, "robot_id"),
    ({"odometry": {"max_wheel_step_rad": 0}}, "odometry.max_wheel_step_rad"),
    ({"geometry": 3}, "geometry"),
    ({"extra": 1}, "extra"),
])
def test_a_bad_value_is_refused_naming_its_key(document: dict, named: str) -> None:
    with pytest.raises(ConfigError) as error:
        parse_config(document, "robot.toml")
    message = str(error.value)
    assert message.startswith("robot.toml: ") and named in message, message


def test_unreadable_or_invalid_files_say_which_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="missing.toml: no such configuration file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[geometry\nwheel_radius_m = 1\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)
