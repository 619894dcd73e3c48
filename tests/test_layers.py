"""The import-layer contract (``docs/architecture.md``): dependencies point one way, Hydra only in the entry points.

Every ``import`` statement of ``cimorl/`` counts, also those inside functions (a lazy import is
still a dependency); docstring examples do not.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cimorl"

#: every layer above the simulator (``cimorl.sim``: the vehicles' motion model and MAVLink peers)
_ABOVE_SIM = {
    "envs",
    "modules",
    "objectives",
    "algorithms",
    "training",
    "apps",
    "experts",
    "metrics",
    "plots",
    "stability",
    "testing",
}
#: layer -> the cimorl subpackages it must never import
FORBIDDEN = {
    "sim": _ABOVE_SIM,
    "envs": {
        "modules",
        "objectives",
        "algorithms",
        "training",
        "apps",
        "experts",
        "metrics",
        "plots",
    },
    "modules": {"envs", "objectives", "algorithms", "training", "apps", "experts"},
    "objectives": {"algorithms", "training", "apps", "experts"},
    "metrics": {"algorithms", "training", "apps", "experts"},
    "plots": {"algorithms", "training", "apps", "experts"},
    "algorithms": {"training", "apps"},
    "training": {"apps"},
    "experts": {"algorithms", "training", "apps"},
    "testing": {"algorithms", "training", "apps"},
    "stability": {"algorithms", "training", "apps", "experts"},
}
#: third-party packages only some modules may import
RESTRICTED = {"hydra": ("apps",), "wandb": ("training/logging.py",)}


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _imports(path: Path, source: str | None = None) -> set[str]:
    """Dotted names imported anywhere in ``path`` (or in ``source`` as if it were ``path``)."""
    text = path.read_text() if source is None else source
    tree = ast.parse(text, filename=str(path))
    package = ".".join(("cimorl", *path.relative_to(PACKAGE).with_suffix("").parts))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: -node.level]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{a.name}" for a in node.names)
    return names


def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0].removesuffix(".py")


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_module_respects_the_layers(path):
    layer = _layer(path)
    forbidden = FORBIDDEN.get(layer, set())
    bad = sorted(
        name
        for name in _imports(path)
        if name.startswith("cimorl.") and name.split(".")[1] in forbidden
    )
    assert not bad, f"{path.relative_to(PACKAGE)} ({layer}) must not import {bad}"
    rel = str(path.relative_to(PACKAGE))
    for package, allowed in RESTRICTED.items():
        used = [n for n in _imports(path) if n == package or n.startswith(package + ".")]
        if used:
            assert rel.startswith(allowed), f"{rel} imports {package}; only {allowed} may"


def _private_imports(path: Path, source: str | None = None) -> list[str]:
    """Private names (a part starting with ``_``) of OTHER layers that ``path`` imports.

    ``cimorl._utils`` is the package-wide helper module every layer may use.
    """
    layer = _layer(path)
    bad = []
    for name in _imports(path, source):
        parts = name.split(".")
        if parts[0] != "cimorl" or len(parts) < 2 or parts[1] in (layer, "_utils"):
            continue
        if any(part.startswith("_") and not part.startswith("__") for part in parts[1:]):
            bad.append(name)
    return sorted(bad)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_imports_another_layers_private_names(path):
    """A name another layer needs is public API there (``Scenario``, ``checked_preference``)."""
    bad = _private_imports(path)
    assert not bad, f"{path.relative_to(PACKAGE)} imports private names of other layers: {bad}"


def test_the_private_name_check_sees_one():
    source = "from cimorl.envs._common import Scenario\nfrom cimorl.modules import _x\n"
    found = _private_imports(PACKAGE / "algorithms" / "_probe.py", source)
    assert found == ["cimorl.envs._common", "cimorl.envs._common.Scenario", "cimorl.modules._x"]
    assert (
        _private_imports(PACKAGE / "envs" / "_probe.py", "from cimorl.envs._common import a\n")
        == []
    )


def _layer_graph() -> dict[str, set[str]]:
    """Layer -> the other cimorl layers its modules import (``_utils`` and ``errors`` included)."""
    graph: dict[str, set[str]] = {}
    for path in _modules():
        layer = _layer(path)
        targets = {n.split(".")[1] for n in _imports(path) if n.startswith("cimorl.")}
        graph.setdefault(layer, set()).update(targets - {layer})
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a path ``[a, b, ..., a]``, or ``None`` if it has none."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return [*path[path.index(node) :], node]
        if node in done:
            return None
        for nxt in sorted(graph.get(node, ())):
            found = visit(nxt, [*path, node])
            if found:
                return found
        done.add(node)
        return None

    for start in sorted(graph):
        found = visit(start, [])
        if found:
            return found
    return None


def test_no_two_layers_import_each_other():
    """The layers form a DAG: no chain of imports leads from a layer back to itself."""
    assert _cycle(_layer_graph()) is None, f"import cycle between layers: {_cycle(_layer_graph())}"


def test_the_cycle_check_sees_a_cycle():
    assert _cycle({"envs": {"sim"}, "sim": {"envs"}}) == ["envs", "sim", "envs"]
    assert _cycle({"envs": {"sim"}, "sim": set()}) is None


def _environment_writes(tree: ast.Module) -> list[int]:
    """Lines of module-level statements (outside functions) that write ``os.environ``/``putenv``."""
    lines = []
    stack: list[ast.AST] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        text = ast.unparse(node) if isinstance(node, ast.stmt) else ""
        if isinstance(node, ast.stmt) and not isinstance(node, (ast.ClassDef, ast.If, ast.Try)):
            writes = ("os.environ[", "os.environ.setdefault", "os.environ.update", "os.putenv")
            if any(w in text for w in writes):
                lines.append(node.lineno)
            continue
        stack.extend(ast.iter_child_nodes(node))
    return lines


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_importing_a_module_leaves_the_process_environment_alone(path):
    """No module sets environment variables at import (``MAVLINK20`` is set where a link opens)."""
    lines = _environment_writes(ast.parse(path.read_text(), filename=str(path)))
    assert not lines, f"{path.relative_to(PACKAGE)} writes os.environ at import (lines {lines})"


def test_the_environment_check_sees_a_write():
    source = 'import os\nos.environ.setdefault("X", "1")\ndef f():\n    os.environ["Y"] = "1"\n'
    assert _environment_writes(ast.parse(source)) == [2]


def test_the_contract_sees_a_violation():
    """The parser finds relative and function-level imports (the check cannot pass vacuously)."""
    source = "def f():\n    from ..objectives import pareto\n    import hydra\n"
    names = _imports(PACKAGE / "envs" / "_probe.py", source)
    assert "cimorl.objectives" in names and "hydra" in names
