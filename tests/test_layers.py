"""The import structure, read from the source (ast), not from running it.

- The packages import downward only: formats from nothing of the project; estimator and vision
  from formats; simulator from formats, estimator and vision; app from any of them; nothing
  outside tests from tests.
- No circular imports between modules at module level (imports inside functions are deferred on
  purpose and are not edges).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "formats", "estimator", "vision", "simulator", "app")
ALLOWED = {
    "common": {"common"},
    "formats": {"common", "formats"},
    "estimator": {"common", "formats", "estimator"},
    "vision": {"common", "formats", "vision"},
    "simulator": {"common", "formats", "estimator", "vision", "simulator"},
    "app": {"common", "formats", "estimator", "vision", "simulator", "app"},
    "benchmarks": {"common", "formats", "estimator", "vision", "simulator", "app", "benchmarks"},
}


def _modules():
    for pkg in (*PACKAGES, "benchmarks"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), path


def _imports(name: str, path: Path, *, top_level_only: bool):
    """Project modules imported by the module (absolute names), with the line of each import."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names]   # a submodule imported by name
    roots = {*PACKAGES, "benchmarks", "tests"}
    return [(m, ln) for m, ln in out if m.split(".")[0] in roots]


def test_packages_import_downward_only_and_nothing_imports_tests():
    bad = []
    for name, path in _modules():
        pkg = name.split(".")[0]
        for mod, line in _imports(name, path, top_level_only=False):
            if mod.split(".")[0] not in ALLOWED[pkg]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_no_circular_imports_at_module_level():
    known = dict(_modules())
    graph = {}
    for name, path in known.items():
        deps = set()
        for mod, _ in _imports(name, path, top_level_only=True):
            while mod and mod not in known:             # a name imported from a module: its module
                mod = mod.rpartition(".")[0]
            if mod and mod != name and not name.startswith(mod + "."):   # a package's own __init__ is not a cycle
                deps.add(mod)
        graph[name] = deps
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "circular imports at module level:\n" + "\n".join(cycles)


MAX_LINES = 450


def test_no_module_over_450_lines():
    lengths = {str(path.relative_to(ROOT)): len(path.read_text().splitlines()) for _, path in _modules()}
    over = sorted(p for p, n in lengths.items() if n > MAX_LINES)
    assert not over, "modules over 450 lines: " + ", ".join(f"{p} ({lengths[p]})" for p in over)


#: The one module that reaches into a library's internals (viser's GUI handler and websocket
#: log), documented there.
INTERNALS = {"app/viewer/patches.py"}


def test_no_private_attribute_of_another_object():
    """``obj._name`` only on ``self``/``cls`` itself, never on another object (``self.x._y``
    included), outside :data:`INTERNALS`."""
    bad = []
    for _, path in _modules():
        rel = str(path.relative_to(ROOT))
        if rel in INTERNALS:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
                continue
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            bad.append(f"{rel}:{node.lineno} {ast.unparse(node)}")
    assert not bad, "private attributes of other objects:\n" + "\n".join(bad)


def test_every_module_has_its_own_test_file():
    """``pkg/sub/name.py`` is tested in ``tests/pkg/sub/test_name.py`` (the tests mirror the modules)."""
    missing = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path.name == "__init__.py":
                continue
            rel = path.relative_to(ROOT)
            test = ROOT / "tests" / rel.parent / f"test_{path.name}"
            if not test.is_file():
                missing.append(f"{rel} (no {test.relative_to(ROOT)})")
    assert not missing, "modules without their own test file:\n" + "\n".join(missing)
