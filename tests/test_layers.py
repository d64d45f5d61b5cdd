"""The package's layers: no module imports from a layer above its own.

From the bottom: the foundations (errors, configuration, files, small numerics, frozen
networks); scenarios; environments; the robot description and the agents; models and
estimators; artifacts; any policy; the residual controller; the baselines; the jobs
(training, fine-tuning, the matrix); evaluation and benchmarks; the command line and the
package's top level.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "dimctrl"
LAYERS = [
    {"errors", "config", "atomic", "logs", "stats", "fastmath", "small_linalg", "observations", "resources",
     "plotting", "batch", "networks", "frozen", "sweep", "version", "imports", "threads"},
    {"scenarios"},
    {"envs"},
    {"rollout", "agents", "robot"},
    {"models", "estimators"},
    {"artifacts"},
    {"policies"},
    {"controllers"},
    {"baselines"},
    {"settings"},
    {"training", "finetune", "matrix"},
    {"evaluate", "bench"},
    {"cli", "dimctrl"},
]  # fmt: skip
LEVEL = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _part(module: str) -> str:
    """The top-level part of the package a module belongs to (``dimctrl`` for the package itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "dimctrl"


def _imports(path: Path) -> list[tuple[str, int]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "dimctrl":
            if node.module == "dimctrl":  # from dimctrl import atomic: the submodule, where it is one
                for alias in node.names:
                    sub = PACKAGE / alias.name
                    named = sub.is_dir() or sub.with_suffix(".py").is_file()
                    found.append((alias.name if named else "dimctrl", node.lineno))
            else:
                found.append((_part(node.module), node.lineno))
        elif isinstance(node, ast.Import):
            found += [(_part(a.name), node.lineno) for a in node.names if a.name.split(".")[0] == "dimctrl"]
    return found


def test_every_part_of_the_package_has_a_layer():
    parts = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir() if p.suffix == ".py" or p.is_dir()}
    parts = {p for p in parts if not p.startswith("_")} | {"dimctrl"}
    assert parts == set(LEVEL), parts ^ set(LEVEL)


def test_no_module_imports_a_layer_above_its_own():
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        mine = "dimctrl" if rel.parts[1:] == ("__init__",) else rel.parts[1]
        for part, line in _imports(path):
            if part != mine and LEVEL[part] > LEVEL[mine]:
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({mine}) imports {part}")
    assert not wrong, "\n".join(wrong)


def test_the_residual_controller_itself_stays_under_250_lines():
    source = (PACKAGE / "controllers" / "horizon.py").read_text(encoding="utf-8")
    node = next(n for n in ast.parse(source).body if isinstance(n, ast.ClassDef) and n.name == "ResidualController")
    assert node.end_lineno - node.lineno + 1 < 250
