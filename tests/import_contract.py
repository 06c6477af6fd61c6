"""The import contract: who may import whom (README, "How it fits together").

- `interfaces/` is the shared vocabulary; it imports only itself.
- `sim/` (the world) imports only `interfaces/` and itself: the simulator must not
  share code with what it tests.
- `components/<name>/` imports `interfaces/` and its own folder only.
- Harnesses drive whole systems and may also import `sim/` and the launcher:
  `components/closed_loop/` (the simulated run and its scorer) and every
  component's `bench.py`.  `components/cli.py` discovers every command.
- `components/closed_loop/replay_cores.py` (a recorded run through the estimator
  and controller cores) may also import those two components, and
  `components/closed_loop/same_frames.py` (a recorded run's frames matched in full)
  the matcher and the estimator.

`python -m tests.import_contract [ROOT]` prints each violation and exits 1 if there is one;
tests/test_import_contract.py runs it on the repository and on a tree with a
violation planted.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

FIRST_PARTY = ("components", "interfaces", "sim")
HARNESS_EXTRAS = ("sim", "components.launcher")
# The offline replay of a recorded run feeds its inputs through the estimator and controller
# cores and compares their outputs with the recorded ones: a system harness that needs those
# two components, and only that module of closed_loop.
CORE_REPLAY = (("components", "closed_loop", "replay_cores.py"), ("components.estimator", "components.controller"))
# Full matching on a recorded run's frames against the pose the run estimated: the matcher and estimator cores.
SAME_FRAMES = (("components", "closed_loop", "same_frames.py"), ("components.estimator", "components.matcher"))


@dataclass(frozen=True)
class Violation:
    path: Path
    line: int
    imported: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: imports {self.imported}"


def imported_modules(source: str, package: tuple[str, ...] = ()) -> list[tuple[int, str]]:
    """(line, module) for every first-party import, at any depth (function-level included).

    `package` is the importing module's package (("components", "controller") for
    components/controller/paper.py); relative imports are resolved against it.
    """
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            base = package[: len(package) - (node.level - 1)]
            module = ".".join(base + ((node.module,) if node.module else ()))
            found.extend((node.lineno, f"{module}.{alias.name}" if not node.module else module)
                         for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            # `from components import matcher` imports components.matcher.
            if node.module in FIRST_PARTY:
                found.extend((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)
            else:
                found.append((node.lineno, node.module))
    return [(line, name) for line, name in found if name.split(".")[0] in FIRST_PARTY]


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def allowed(module_parts: tuple[str, ...], imported: str) -> bool:
    """May the file at `module_parts` (path parts under the repository root) import `imported`?"""
    top = module_parts[0]
    if top == "interfaces":
        return _within(imported, "interfaces")
    if top == "sim":
        return _within(imported, "interfaces") or _within(imported, "sim")
    if top != "components":
        return True
    if len(module_parts) == 2:  # components/cli.py, components/__init__.py
        return module_parts[1] in ("cli.py", "__init__.py") or _within(imported, "interfaces")
    own = f"components.{module_parts[1]}"
    if _within(imported, "interfaces") or _within(imported, own):
        return True
    harness = module_parts[1] == "closed_loop" or module_parts[-1] == "bench.py"
    for module, cores in (CORE_REPLAY, SAME_FRAMES):
        if tuple(module_parts) == module and any(_within(imported, core) for core in cores):
            return True
    return harness and any(_within(imported, extra) for extra in HARNESS_EXTRAS)


def violations(root: Path) -> list[Violation]:
    found: list[Violation] = []
    for top in FIRST_PARTY:
        for path in sorted((root / top).rglob("*.py")):
            parts = path.relative_to(root).parts
            package = parts[:-1]
            for line, name in imported_modules(path.read_text(encoding="utf-8"), package):
                if not allowed(parts, name):
                    found.append(Violation(path.relative_to(root), line, name))
    return found


def main(argv: list[str]) -> int:
    root = Path(argv[0]) if argv else Path(__file__).resolve().parent.parent
    found = violations(root)
    for violation in found:
        print(f"import contract: {violation}")
    print(f"import contract: {'broken' if found else 'kept'} ({len(found)} violations)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
