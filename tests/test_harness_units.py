"""The harness's pure parts: sizes, where UML's memory goes, the guest's environment and command."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.vcan import harness

KERNEL = harness.UmlKernel(binary=Path("/usr/bin/linux.uml"), version="6.1.176", modules=(Path("/m/can.ko"),))


@pytest.mark.parametrize(
    ("text", "expected"), [("1G", 1 << 30), ("768M", 768 << 20), ("65536k", 64 << 20), ("4096", 4096)]
)
def test_sizes_parse_like_the_kernels(text: str, expected: int) -> None:
    assert harness.parse_size(text) == expected


@pytest.mark.parametrize("text", ["", "1.5G", "-1G", "0", "1T", "G"])
def test_bad_sizes_are_refused(text: str) -> None:
    with pytest.raises(harness.HarnessError, match="bad memory size"):
        harness.parse_size(text)


def test_memory_goes_to_the_first_directory_with_room(tmp_path: Path) -> None:
    assert harness.memory_dir(1 << 20, [tmp_path / "missing", tmp_path]) == tmp_path


def test_no_directory_with_room_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(harness.HarnessError, match="no room for UML"):
        harness.memory_dir(1 << 60, [tmp_path])


def test_the_guest_environment_is_built_not_inherited(tmp_path: Path) -> None:
    python = Path("/repo/.venv/bin/python")
    host = {"CI": "true", "OBJSERVO_UML_TIMEOUT": "5", "PATH": "/host/bin", "HOME": "/root", "SECRET": "x"}
    env = harness.inner_environment(tmp_path, python, {"EXTRA": "1"}, host=host)
    assert env["PATH"].split(":")[0] == "/repo/.venv/bin"
    assert "/host/bin" not in env["PATH"]
    assert env["HOME"].startswith(str(tmp_path / "scratch"))
    assert env["TMPDIR"].startswith(str(tmp_path / "scratch"))
    assert env["CI"] == "true" and env["OBJSERVO_UML_TIMEOUT"] == "5" and env["EXTRA"] == "1"
    assert env["OBJSERVO_IN_UML"] == "1"
    assert "SECRET" not in env


def test_the_guest_gets_the_command_and_environment_verbatim(tmp_path: Path) -> None:
    awkward = ["-k", "name with spaces and 'quotes'", "$HOME", "a\"b", "*"]
    env = {"ODD": "it's $PATH; `x`"}
    harness.prepare_run_dir(tmp_path, KERNEL, ["printf", "%s\\n", *awkward], env, cwd=Path("/"))
    # Source the files the way uml_init.sh does, in the same POSIX shell.
    shown = subprocess.run(
        ["sh", "-c", 'setup_failed() { exit 99; }; . ./env.sh; . ./command.sh; "$@"; printf "%s\\n" "$ODD" "$PWD"'],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert shown.stdout.splitlines() == [*awkward, env["ODD"], "/"]
    assert (tmp_path / "modules").read_text() == "/m/can.ko\n"
    assert (tmp_path / "init").stat().st_mode & 0o111


def test_kernel_command_line_paths_must_not_hold_blanks(tmp_path: Path) -> None:
    with pytest.raises(harness.HarnessError, match="blanks"):
        harness.check_kernel_argument(tmp_path / "a b")


def test_cli_arguments_split_at_the_double_dash() -> None:
    assert harness.split_at_double_dash(["--timeout", "5", "--", "-m", "vcan", "--", "x"]) == (
        ["--timeout", "5"],
        ["-m", "vcan", "--", "x"],
    )
    assert harness.split_at_double_dash(["--where", "uml"]) == (["--where", "uml"], [])
