"""Run pytest where a real SocketCAN ``vcan0`` exists.

A kernel without CAN (as on some CI machines) cannot run SocketCAN tests at all.
Debian's ``user-mode-linux`` package is a real Linux kernel that runs as an
ordinary process: it boots the host's own root file system through hostfs, so
the repository, its ``.venv`` and can-utils are all visible inside, and it has
``can``, ``can-raw`` and ``vcan`` as modules.  :func:`run_in_uml` boots it with
``uml_init.sh`` as PID 1, which loads those modules, creates ``vcan0``, runs
pytest, and writes pytest's exit status to a file on hostfs: UML itself exits 0
whatever happened inside, so that file is the verdict.

When the host can have a ``vcan0`` of its own, the tests run there directly
(:func:`host_vcan_ready`, :func:`run_on_host`).

Command line (used by ``tests/run.sh``)::

    python -m tests.vcan.harness [--where auto|host|uml] [--timeout S] [--mem 1G] -- PYTEST_ARGS

Its exit status is pytest's, or one of the ``EXIT_*`` codes below.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

REPO_ROOT = Path(__file__).resolve().parents[2]
INIT_SCRIPT = Path(__file__).with_name("uml_init.sh")
XSTATE_SHIM_SOURCE = Path(__file__).with_name("uml_xstate_shim.c")
VCAN_CHANNEL = "vcan0"

UML_BINARY = Path("/usr/bin/linux.uml")
UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
# Load order matters for insmod (no dependency resolution): can before can-raw
# and can-bcm; can-bcm serves python-can's send_periodic.
CAN_MODULES = (
    "kernel/net/can/can.ko",
    "kernel/net/can/can-raw.ko",
    "kernel/net/can/can-bcm.ko",
    "kernel/drivers/net/can/dev/can-dev.ko",
    "kernel/drivers/net/can/vcan.ko",
)

DEFAULT_TIMEOUT_S = 900.0
DEFAULT_MEM = "1G"
GUEST_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
# Host variables the inner run inherits; everything else is set explicitly.
PASSED_THROUGH_PREFIXES = ("OBJSERVO_",)
PASSED_THROUGH_NAMES = ("CI",)

EXIT_TIMEOUT = 124  # the run outlived its timeout and was killed
EXIT_NO_STATUS = 125  # UML ended without the guest reporting a status
EXIT_SETUP_FAILED = 126  # written by uml_init.sh: the guest could not be set up
EXIT_CANNOT_RUN = 127  # UML cannot be started here (see HarnessError)


class HarnessError(RuntimeError):
    """UML cannot be run here: missing kernel or modules, no room for its memory, ..."""


@dataclass(frozen=True)
class UmlKernel:
    """An installed User-Mode Linux kernel and the CAN modules built for it."""

    binary: Path
    version: str
    modules: tuple[Path, ...]


def find_uml_kernel(binary: Path = UML_BINARY, modules_root: Path = UML_MODULES_ROOT) -> UmlKernel:
    """The installed UML kernel, or :class:`HarnessError` saying what to install."""
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise HarnessError(f"{binary} is missing: install Debian's user-mode-linux package")
    try:
        probe = subprocess.run(
            [str(binary), "--version"], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL
        )
    except (OSError, subprocess.TimeoutExpired) as error:
        raise HarnessError(f"{binary} --version failed: {error}") from error
    version = probe.stdout.strip()
    if probe.returncode != 0 or not re.fullmatch(r"[0-9][\w.+~-]*", version):
        raise HarnessError(f"{binary} --version gave no kernel version: {probe.stdout!r} {probe.stderr!r}")
    modules = tuple(modules_root / version / relative for relative in CAN_MODULES)
    missing = [str(module) for module in modules if not module.is_file()]
    if missing:
        raise HarnessError(f"UML kernel {version} lacks CAN modules: {', '.join(missing)}")
    return UmlKernel(binary=binary, version=version, modules=modules)


def default_python(repo_root: Path = REPO_ROOT) -> Path:
    """The repository's virtual-environment interpreter (not resolved: a venv is found through its symlink)."""
    python = repo_root / ".venv" / "bin" / "python"
    if not python.exists():
        raise HarnessError(f"{python} is missing: run tests/run.sh, which creates the environment")
    return python


def parse_size(text: str) -> int:
    """Bytes in a kernel-style size such as ``1G``, ``512M`` or ``65536K``."""
    match = re.fullmatch(r"([1-9][0-9]*)([KMG]?)", text.strip().upper())
    if match is None:
        raise HarnessError(f"bad memory size {text!r}: expected e.g. 1G or 768M")
    number, unit = match.groups()
    return int(number) * {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30}[unit]


def memory_dir(mem_bytes: int, candidates: Sequence[Path]) -> Path:
    """Where UML may put the file backing its RAM.

    UML maps its memory from a deleted file in ``$TMPDIR`` (else /dev/shm).  A
    directory too small for it (a container's 64 MiB /dev/shm, say) kills the
    guest with SIGBUS once it touches enough memory, and a ``noexec`` mount
    stops UML from starting, so the first candidate with room is chosen.
    """
    margin = 64 << 20
    for candidate in candidates:
        if not (candidate.is_dir() and os.access(candidate, os.W_OK | os.X_OK)):
            continue
        stats = os.statvfs(candidate)
        if stats.f_flag & os.ST_NOEXEC:
            continue
        if stats.f_bavail * stats.f_frsize >= mem_bytes + margin:
            return candidate
    raise HarnessError(
        f"no room for UML's {mem_bytes >> 20} MiB of memory in any of "
        f"{', '.join(map(str, candidates))}: free some space or pass a smaller --mem"
    )


def inner_environment(
    run_dir: Path, python: Path, extra: Mapping[str, str] | None = None, host: Mapping[str, str] | None = None
) -> dict[str, str]:
    """The environment of the command run inside the guest.

    Built from scratch (PID 1 starts with almost nothing): the venv's bin first
    on PATH, a private HOME and TMPDIR on a guest tmpfs, UTF-8, unbuffered
    Python so output streams, ``OBJSERVO_IN_UML=1`` so a test can tell where it
    runs, plus the host's ``CI`` and ``OBJSERVO_*`` variables and ``extra``.
    """
    host = os.environ if host is None else host
    scratch = run_dir / "scratch"
    env = {name: value for name, value in host.items() if name.startswith(PASSED_THROUGH_PREFIXES)}
    env.update({name: host[name] for name in PASSED_THROUGH_NAMES if name in host})
    env.update(
        {
            "PATH": f"{python.parent}:{GUEST_PATH}",
            "VIRTUAL_ENV": str(python.parent.parent),
            "HOME": str(scratch / "home"),
            "TMPDIR": str(scratch / "tmp"),
            "LANG": "C.UTF-8",
            "TERM": "dumb",
            "COLUMNS": "100",
            "PYTHONUNBUFFERED": "1",
            "OBJSERVO_IN_UML": "1",
        }
    )
    env.update(extra or {})
    return env


def check_kernel_argument(path: Path) -> None:
    """Refuse a path the kernel command line cannot carry: it splits on blanks, and its quoting is fragile."""
    if re.search(r"[\s\"']", str(path)):
        raise HarnessError(f"path {path} holds blanks or quotes; use a work directory without them")


def prepare_run_dir(
    run_dir: Path, kernel: UmlKernel, command: Sequence[str], env: Mapping[str, str], cwd: Path
) -> None:
    """Write the guest's init and its inputs (see uml_init.sh) into ``run_dir``."""
    init = run_dir / "init"
    shutil.copyfile(INIT_SCRIPT, init)
    init.chmod(0o755)
    (run_dir / "scratch").mkdir()
    (run_dir / "modules").write_text("".join(f"{module}\n" for module in kernel.modules))
    (run_dir / "env.sh").write_text(
        "".join(f"export {name}={shlex.quote(value)}\n" for name, value in sorted(env.items()))
    )
    (run_dir / "command.sh").write_text(
        f'cd -- {shlex.quote(str(cwd))} || setup_failed "cannot enter {cwd}"\n'
        f"set -- {shlex.join(command)}\n"
    )


def build_xstate_shim(run_dir: Path) -> Path | None:
    """Compile uml_xstate_shim.c (LD_PRELOAD for UML) into run_dir; None when no C compiler is here.

    UML 6.1 cannot restore a guest process's registers on a host whose XSAVE
    area outgrows its buffer (Intel AMX): every guest process dies of SIGSEGV
    and the kernel panics at init.  The shim completes the short ptrace call;
    elsewhere it passes every call through unchanged.
    """
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return None
    library = run_dir / "uml_xstate_shim.so"
    result = subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", str(library), str(XSTATE_SHIM_SOURCE), "-ldl"],
                            capture_output=True, text=True)
    if result.returncode != 0:
        raise HarnessError(f"cannot compile {XSTATE_SHIM_SOURCE.name}: {result.stderr.strip()}")
    return library


def uml_command_line(kernel: UmlKernel, run_dir: Path, mem: str) -> list[str]:
    """argv booting the host root read-write, the console on our stdout, kernel chatter quiet."""
    return [
        str(kernel.binary),
        f"mem={mem}",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={run_dir / 'init'}",
        "con=null",
        "con0=null,fd:1",
        "quiet",
        "loglevel=2",
    ]


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _exited_unreaped(pid: int, deadline: float) -> bool:
    """Wait until ``pid`` exits or ``deadline`` passes, leaving it unreaped.

    An unreaped leader keeps its process-group id from being reused, so the
    group can then be killed without any risk of hitting another process.
    """
    while True:
        if os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def _pump(source: io.BufferedReader, sinks: Sequence[TextIO]) -> None:
    # The guest's console is a tty: lines end in CR LF, and pytest redraws its
    # "collecting" line with CRs; keep what a terminal would finally show.
    for raw in source:
        line = raw.decode("utf-8", errors="replace").replace("\r\n", "\n")
        line = line.rsplit("\r", 1)[-1] if "\r" in line.rstrip("\r") else line.replace("\r", "")
        for sink in sinks:
            sink.write(line)
            sink.flush()


def _tail(path: Path, lines: int = 20) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-lines:])
    except OSError:
        return ""


def run_in_uml(
    pytest_args: Sequence[str],
    timeout_s: float = DEFAULT_TIMEOUT_S,
    *,
    python: Path | None = None,
    cwd: Path = REPO_ROOT,
    work_dir: Path | None = None,
    mem: str = DEFAULT_MEM,
    env: Mapping[str, str] | None = None,
    kernel: UmlKernel | None = None,
    output: TextIO | None = None,
) -> int:
    """Run ``python -m pytest --color=no -p no:cacheprovider PYTEST_ARGS`` inside UML on a real vcan0.

    Returns pytest's exit status from inside the guest, :data:`EXIT_TIMEOUT`
    when the whole run (boot included) outlived ``timeout_s`` and was killed,
    :data:`EXIT_SETUP_FAILED` when the guest could not load CAN or create
    vcan0, :data:`EXIT_NO_STATUS` when UML ended without a verdict.  The
    guest's console (pytest's output) streams to ``output`` (default stdout).
    The run directory is made under ``work_dir`` (default: the temp dir) and
    removed after a pass; after a failure it is kept and its path printed.
    Raises :class:`HarnessError` when UML cannot be started here at all.
    """
    output = sys.stdout if output is None else output
    kernel = find_uml_kernel() if kernel is None else kernel
    python = default_python() if python is None else python
    base = Path(tempfile.gettempdir()) if work_dir is None else work_dir
    check_kernel_argument(base)
    uml_env = dict(os.environ, TMPDIR=str(memory_dir(parse_size(mem), [Path("/dev/shm"), base])))
    run_dir = Path(tempfile.mkdtemp(prefix="objservo-uml-", dir=base))
    command = [str(python), "-m", "pytest", "--color=no", "-p", "no:cacheprovider", *pytest_args]
    prepare_run_dir(run_dir, kernel, command, inner_environment(run_dir, python, env), cwd)
    shim = build_xstate_shim(run_dir)
    if shim is not None:
        uml_env["LD_PRELOAD"] = " ".join(filter(None, [str(shim), uml_env.get("LD_PRELOAD", "")]))

    console_log = run_dir / "console.log"
    kernel_log = run_dir / "uml-stderr.log"
    with console_log.open("w") as console, kernel_log.open("wb") as stderr:
        uml = subprocess.Popen(
            uml_command_line(kernel, run_dir, mem),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=stderr,
            env=uml_env,
            cwd=run_dir,
            start_new_session=True,  # its own process group, killed whole on timeout
        )
        assert uml.stdout is not None
        pump = threading.Thread(target=_pump, args=(uml.stdout, (output, console)), daemon=True)
        pump.start()
        try:
            exited = _exited_unreaped(uml.pid, time.monotonic() + timeout_s)
        finally:
            # Kills what is left of the guest (all of it on timeout or Ctrl-C,
            # stray helper processes otherwise) while the leader is unreaped.
            _kill_group(uml.pid)
            uml.wait()
            pump.join(timeout=10)

    status_text = (run_dir / "status").read_text().strip() if (run_dir / "status").exists() else ""
    if not exited:
        print(f"uml: no verdict after {timeout_s:g} s: killed User-Mode Linux (pid {uml.pid})", file=output)
        code = EXIT_TIMEOUT
    elif status_text.isdigit():
        code = int(status_text)
        if code == EXIT_SETUP_FAILED:
            print("uml: the guest could not be set up for CAN (see above)", file=output)
    else:
        print(
            f"uml: User-Mode Linux ended (exit {uml.returncode}) without the guest reporting a status; "
            f"its last messages:\n{_tail(kernel_log)}{_tail(console_log)}",
            file=output,
        )
        code = EXIT_NO_STATUS
    if code == 0:
        shutil.rmtree(run_dir, ignore_errors=True)
    else:
        print(f"uml: run files kept in {run_dir}", file=output)
    return code


def _interface_up(channel: str) -> bool:
    flags = Path("/sys/class/net", channel, "flags")
    return flags.exists() and int(flags.read_text(), 16) & 0x1 == 0x1  # IFF_UP


def _socketcan_opens(channel: str) -> bool:
    try:
        import can

        with can.Bus(interface="socketcan", channel=channel):
            return True
    except Exception:  # any failure means "not usable here"; the caller falls back to UML
        return False


def host_vcan_ready(channel: str = VCAN_CHANNEL) -> tuple[bool, bool]:
    """Whether the host has ``channel`` up and usable, creating it when allowed.

    Returns ``(ready, created)``: ``created`` says this call added the interface
    (so :func:`remove_host_vcan` should take it away again).
    """
    created = False
    if not Path("/sys/class/net", channel).exists():
        if shutil.which("ip") is None:
            return False, False
        add = subprocess.run(["ip", "link", "add", "dev", channel, "type", "vcan"], capture_output=True)
        if add.returncode != 0:
            return False, False
        created = True
    if not _interface_up(channel):
        subprocess.run(["ip", "link", "set", "up", channel], capture_output=True)
    return _interface_up(channel) and _socketcan_opens(channel), created


def remove_host_vcan(channel: str = VCAN_CHANNEL) -> None:
    """Delete a vcan interface that :func:`host_vcan_ready` created."""
    subprocess.run(["ip", "link", "delete", "dev", channel], capture_output=True)


def run_on_host(pytest_args: Sequence[str], *, python: Path | None = None, cwd: Path = REPO_ROOT) -> int:
    """Run pytest on the host, where vcan0 exists; returns its exit status."""
    python = default_python() if python is None else python
    return subprocess.run([str(python), "-m", "pytest", *pytest_args], cwd=cwd).returncode


def split_at_double_dash(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """The harness's own arguments and, after the first ``--``, pytest's."""
    if "--" in argv:
        index = list(argv).index("--")
        return list(argv[:index]), list(argv[index + 1 :])
    return list(argv), []


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: run PYTEST_ARGS on a real vcan0, on the host when possible, else in UML."""
    own_args, pytest_args = split_at_double_dash(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m tests.vcan.harness",
        description="Run pytest on a real SocketCAN vcan0: on the host when it can have one, "
        "else inside User-Mode Linux.  Arguments after -- go to pytest.",
    )
    parser.add_argument(
        "--where",
        choices=("auto", "host", "uml"),
        default=os.environ.get("OBJSERVO_VCAN_WHERE", "auto"),
        help="auto (default, or $OBJSERVO_VCAN_WHERE): the host when it has or can create vcan0, else UML",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=float(os.environ.get("OBJSERVO_UML_TIMEOUT", DEFAULT_TIMEOUT_S)),
        help="seconds before a UML run is killed and fails (default $OBJSERVO_UML_TIMEOUT or %(default)s)",
    )
    parser.add_argument(
        "--mem",
        default=os.environ.get("OBJSERVO_UML_MEM", DEFAULT_MEM),
        help="UML guest memory (default $OBJSERVO_UML_MEM or %(default)s)",
    )
    options = parser.parse_args(own_args)

    where, created = options.where, False
    if where in ("auto", "host"):
        ready, created = host_vcan_ready()
        if ready:
            where = "host"
        elif where == "host":
            print(f"vcan tests: the host has no usable {VCAN_CHANNEL} and cannot create one", flush=True)
            return EXIT_CANNOT_RUN
        else:
            where = "uml"
    try:
        if where == "host":
            print(f"vcan tests: running on the host ({VCAN_CHANNEL})", flush=True)
            try:
                return run_on_host(pytest_args)
            finally:
                if created:
                    remove_host_vcan()
        kernel = find_uml_kernel()
        print(f"vcan tests: running inside User-Mode Linux (kernel {kernel.version})", flush=True)
        return run_in_uml(pytest_args, options.timeout, kernel=kernel, mem=options.mem)
    except HarnessError as error:
        print(f"vcan tests: cannot run: {error}", flush=True)
        return EXIT_CANNOT_RUN


if __name__ == "__main__":
    sys.exit(main())
