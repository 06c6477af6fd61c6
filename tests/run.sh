#!/usr/bin/env bash
# The project's test command.
#
#   bash tests/run.sh [--host-only | --vcan-only] [PYTEST_ARGS...]
#
# Creates the environment in .venv at the repository root when it is missing
# (or pyproject.toml changed since it was installed), then runs
#   1. the host tests:  pytest -m "not vcan" PYTEST_ARGS
#   2. the vcan tests:  pytest -m vcan PYTEST_ARGS on a real SocketCAN vcan0:
#      on the host when it has or can create one, else inside User-Mode Linux
#      (tests/vcan/harness.py; override with OBJSERVO_VCAN_WHERE=host|uml).
# Exits non-zero when either run fails, including when it collects no tests.
#
# Environment: OBJSERVO_UML_TIMEOUT (seconds, default 900) kills a hung UML run;
# OBJSERVO_UML_MEM (default 1G) is the guest's memory.
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

run_host=1
run_vcan=1
case "${1:-}" in
    --host-only) run_vcan=0; shift ;;
    --vcan-only) run_host=0; shift ;;
    -h|--help) sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
esac

seconds_since() { echo $(( $(date +%s) - $1 )); }

setup_start=$(date +%s)
python=.venv/bin/python
stamp=.venv/.objservo-installed
wanted_stamp=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [[ ! -x $python ]]; then
    echo "tests: creating .venv"
    python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || { echo "tests: python3 must be 3.11 or newer (found $(python3 --version 2>&1))" >&2; exit 2; }
    python3 -m venv .venv
fi
if [[ ! -f $stamp || $(cat "$stamp") != "$wanted_stamp" ]]; then
    echo "tests: installing the project and its test dependencies into .venv"
    "$python" -m pip install --quiet --disable-pip-version-check -e ".[test]"
    echo "$wanted_stamp" > "$stamp"
    echo "tests: environment ready ($(seconds_since "$setup_start") s)"
fi

# Reports one pytest phase; a status of 5 ("no tests collected") counts as failure.
verdict() {
    local name=$1 status=$2 took
    took="$(seconds_since "$phase_start") s"
    if [[ $status -eq 0 ]]; then
        echo "tests: $name: passed ($took)"
    elif [[ $status -eq 5 ]]; then
        echo "tests: $name: FAILED: no tests collected (pytest exit 5) ($took)"
    else
        echo "tests: $name: FAILED (exit $status) ($took)"
    fi
    [[ $status -eq 0 ]]
}

failed=()
if (( run_host )); then
    echo "tests: host tests (pytest -m 'not vcan')"
    phase_start=$(date +%s)
    status=0
    "$python" -m pytest -m "not vcan" "$@" || status=$?
    verdict "host tests" "$status" || failed+=("host")
fi
if (( run_vcan )); then
    echo "tests: vcan tests (pytest -m vcan) on a real vcan0"
    phase_start=$(date +%s)
    status=0
    "$python" -m tests.vcan.harness -- -m vcan "$@" || status=$?
    verdict "vcan tests" "$status" || failed+=("vcan")
fi

if (( ${#failed[@]} )); then
    echo "tests: FAILED: ${failed[*]}"
    exit 1
fi
echo "tests: all passed"
