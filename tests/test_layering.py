"""Dependencies point one way: the SDK (host/) and the planner never import the simulator.

The simulator is one backend behind the SDK's seams (ports, arm endpoint,
camera endpoint, cell file), as hardware is; a host module that imports
`rpgrip.sim`, even lazily inside a function, would make the real cell need it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOWER = ("host", "planner", "protocol")


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module name an import statement of `path` names, with its line."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.append((node.lineno, node.module))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute | ast.Name)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value))
    return out


@pytest.mark.parametrize("package", LOWER)
def test_no_module_below_the_simulator_imports_it(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no Python files under {package}/"
    bad = [
        f"{f.relative_to(ROOT)}:{line}: {name}"
        for f in files
        for line, name in _imports(f)
        if name == "rpgrip.sim" or name.startswith("rpgrip.sim.")
    ]
    assert not bad, "modules below the simulator import it:\n" + "\n".join(bad)


def test_the_check_sees_a_lazy_import(tmp_path: Path) -> None:
    """The scan must catch an import inside a function and import_module too."""
    f = tmp_path / "m.py"
    f.write_text(
        "def f():\n    from rpgrip.sim.world import World\n"
        "import importlib\nimportlib.import_module('rpgrip.sim.scenes')\n"
    )
    assert [n for _, n in _imports(f)] == ["importlib", "rpgrip.sim.world", "rpgrip.sim.scenes"]
