"""The `objservo` command.

Subcommands are not listed here: each component folder (and `sim/`) that offers
commands has a `commands.py` with a `register(registry)` function, found at start
up.  A component adds a command by adding to its own `commands.py`, so no shared
file has to change, and `objservo --help` lists exactly what is installed.

A `commands.py` must stay cheap to import (argparse set-up only): heavy imports
belong inside the `run` functions, so `objservo --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

Configure = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]

# Packages whose direct subpackages may hold a `commands.py`, plus packages that
# may hold one themselves.
_COMPONENT_PARENTS = ("components",)
_STANDALONE = ("sim", "interfaces")


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    configure: Configure
    run: Run


class CommandRegistry:
    """What `commands.py` modules register into: top-level commands and benchmarks."""

    def __init__(self) -> None:
        self.commands: dict[str, Command] = {}
        self.benches: dict[str, Command] = {}
        self.runnables: dict[str, Command] = {}

    def add(self, name: str, help: str, configure: Configure, run: Run) -> None:
        self._insert(self.commands, Command(name, help, configure, run))

    def add_bench(self, name: str, help: str, configure: Configure, run: Run) -> None:
        """A benchmark, run as `objservo bench NAME`; by convention it takes --json."""
        self._insert(self.benches, Command(name, help, configure, run))

    def add_runnable(self, name: str, help: str, configure: Configure, run: Run) -> None:
        """A component's process, run as `objservo run NAME --config FILE`."""
        self._insert(self.runnables, Command(name, help, configure, run))

    @staticmethod
    def _insert(table: dict[str, Command], command: Command) -> None:
        if command.name in table:
            raise RuntimeError(f"command {command.name!r} is registered twice")
        table[command.name] = command


def _command_modules() -> list[str]:
    names: list[str] = []
    for parent in _COMPONENT_PARENTS:
        package = importlib.import_module(parent)
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
            if info.ispkg:
                names.append(f"{parent}.{info.name}.commands")
    names.extend(f"{name}.commands" for name in _STANDALONE)
    return names


def discover() -> CommandRegistry:
    registry = CommandRegistry()
    for module_name in _command_modules():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as error:
            if error.name is not None and module_name.startswith(error.name):
                continue  # that package, or its commands module, is not there: no commands

            raise
        module.register(registry)
    return registry


def build_parser(registry: CommandRegistry) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="objservo",
        description="Object servoing of a differential-drive robot from one camera.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in sorted(registry.commands.values(), key=lambda c: c.name):
        child = sub.add_parser(command.name, help=command.help, description=command.help)
        command.configure(child)
        child.set_defaults(_run=command.run)
    for group, table, help_text in (
        ("run", registry.runnables, "run one component's process"),
        ("bench", registry.benches, "benchmarks that print figures (and JSON with --json)"),
    ):
        if not table:
            continue
        group_parser = sub.add_parser(group, help=help_text, description=help_text)
        group_sub = group_parser.add_subparsers(dest=group, metavar=group.upper(), required=True)
        for command in sorted(table.values(), key=lambda c: c.name):
            child = group_sub.add_parser(command.name, help=command.help, description=command.help)
            command.configure(child)
            child.set_defaults(_run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(discover())
    args = parser.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
