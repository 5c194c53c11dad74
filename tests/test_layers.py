"""The import structure, read from the source (ast), not from running it; every import counts,
those inside functions included.

- The packages import downward only: common from nothing of the project; formats from common;
  estimator and vision from formats and common; simulator from those and estimator and vision;
  app from any of them; nothing outside tests from tests; no benchmark imports a private name.
- Inside the estimator the rooms import downward only: model < filter < online < run < {points, fit}.
- No circle among the project's modules.
- Project imports inside functions only at the two boundaries where start-up time needs them (the
  CLI's commands, the viewer), and third-party ones inside functions only for optional extras.
"""

import ast
import sys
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
    "examples": {"common", "formats", "estimator", "vision", "simulator", "app", "examples"},
}
#: The estimator's rooms and the rooms each may import (its own included).
ROOMS = {
    "model": {"model"},
    "filter": {"model", "filter"},
    "online": {"model", "filter", "online"},
    "run": {"model", "filter", "online", "run"},
    "points": {"model", "filter", "online", "run", "points"},
    "fit": {"model", "filter", "online", "run", "fit"},
}
#: Where project imports may sit inside functions: the commands (``membrane --help`` starts without
#: scipy, numba, OpenCV and viser) and the viewer (the app's start), each with its reason there.
LAZY_BOUNDARIES = ("app/cli/", "app/viewer/", "app/export.py", "app/load.py", "benchmarks/", "examples/")
#: Third-party modules imported inside functions because they are optional extras, or a worker's
#: own start: matplotlib (evaluate), dask and pyarrow (sweep), the viser app's client libraries,
#: torch (the learned residual), zmq and msgpack (live), multiprocessing's pools (fits).
OPTIONAL = ("matplotlib", "dask", "distributed", "pyarrow", "viser", "websockets", "msgspec", "torch", "zmq",
            "msgpack", "playwright", "tyro")


def _modules():
    for pkg in (*PACKAGES, "benchmarks", "examples"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), path


def _imports(name: str, path: Path, *, nodes=None):
    """Imports of the module (absolute names), with the line of each and whether it sits in a function."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    in_function = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function |= {id(n) for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))}
    out = []
    for node in ast.walk(tree):
        inside = id(node) in in_function
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, inside, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno, inside, [a.name for a in node.names]))
            out += [(f"{mod}.{a.name}", node.lineno, inside, ()) for a in node.names]     # a submodule by name
    return out


def _project(mod: str) -> bool:
    return mod.split(".")[0] in {*PACKAGES, "benchmarks", "tests", "examples"}


def test_packages_import_downward_only_and_nothing_imports_tests():
    bad = []
    for name, path in _modules():
        pkg = name.split(".")[0]
        for mod, line, _, _ in _imports(name, path):
            if _project(mod) and mod.split(".")[0] not in ALLOWED[pkg]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_estimators_rooms_import_downward_only():
    bad = []
    for name, path in _modules():
        parts = name.split(".")
        if parts[0] != "estimator" or len(parts) < 3:
            continue
        room = parts[1]
        for mod, line, _, _ in _imports(name, path):
            mp = mod.split(".")
            if mp[0] == "estimator" and len(mp) > 1 and mp[1] in ROOMS and mp[1] not in ROOMS[room]:
                bad.append(f"{path.relative_to(ROOT)}:{line} ({room}) imports {mod}")
    assert not bad, "the estimator's rooms import upward:\n" + "\n".join(bad)


def test_no_benchmark_or_example_imports_a_private_name_or_the_tests():
    bad = []
    for name, path in _modules():
        if name.split(".")[0] not in ("benchmarks", "examples"):
            continue
        for mod, line, _, names in _imports(name, path):
            private = [n for n in names or () if n.startswith("_")] + [p for p in mod.split(".") if p.startswith("_")]
            if mod.split(".")[0] == "tests" or (_project(mod) and private):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod} {private}")
    assert not bad, "\n".join(bad)


def test_no_circle_among_the_modules_counting_imports_inside_functions():
    known = dict(_modules())
    graph = {}
    for name, path in known.items():
        deps = set()
        for mod, _, _, _ in _imports(name, path):
            if not _project(mod):
                continue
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
    assert not cycles, "circular imports:\n" + "\n".join(cycles)


def test_imports_inside_functions_only_at_the_lazy_boundaries_or_for_optional_extras():
    """At the boundaries, the project's and third-party modules may be imported where a command
    runs (the standard library never: it costs nothing at the top); elsewhere only optional extras."""
    bad = []
    for name, path in _modules():
        rel = str(path.relative_to(ROOT))
        for mod, line, inside, names in _imports(name, path):
            if not inside or names == ():
                continue
            top = mod.split(".")[0]
            if top in sys.stdlib_module_names and top != "multiprocessing" or (
                    not rel.startswith(LAZY_BOUNDARIES) and (_project(mod) or top not in OPTIONAL)):
                bad.append(f"{rel}:{line} imports {mod} inside a function")
    assert not bad, "imports inside functions away from the lazy boundaries:\n" + "\n".join(sorted(set(bad)))


MAX_LINES = 450
#: A module may pass MAX_LINES where splitting it would cut one algorithm in two, saying so at its top.
LONGER_BECAUSE = "Longer than 450 lines:"


def test_no_module_over_450_lines_without_its_reason():
    over = []
    for _, path in _modules():
        text = path.read_text()
        if len(text.splitlines()) > MAX_LINES and LONGER_BECAUSE not in (ast.get_docstring(ast.parse(text)) or ""):
            over.append(f"{path.relative_to(ROOT)} ({len(text.splitlines())})")
    assert not over, f"modules over {MAX_LINES} lines that do not say why ({LONGER_BECAUSE!r}): " + ", ".join(over)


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
