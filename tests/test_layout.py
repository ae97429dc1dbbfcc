"""The code's layout as the README states it: modules that each own one thing, the layering, the
public surface. These are rules of the codebase (issue 9), checked so that they stay true."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pendulum_rig", "identification", "mhe", "pendulum_mhe")
#: ``pendulum_rig`` <- ``identification`` <- ``mhe`` <- ``pendulum_mhe`` (the users' one import):
#: a package imports only those below it.
BELOW = {"pendulum_rig": set(), "identification": {"pendulum_rig"}, "mhe": {"pendulum_rig", "identification"},
         "pendulum_mhe": {"pendulum_rig", "identification", "mhe"}}
MODULES = sorted(p.relative_to(ROOT) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
#: The issue's bound ("no module over ~700 lines"): beyond it a module holds more than one thing.
MAX_LINES = 700


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


@pytest.mark.parametrize("module", MODULES, ids=str)
def test_no_module_is_over_700_lines(module):
    n = len((ROOT / module).read_text().splitlines())
    assert n <= MAX_LINES, f"{module}: {n} lines"


@pytest.mark.parametrize("module", MODULES, ids=str)
def test_imports_go_down_the_layers_and_never_into_another_package_s_privates(module):
    pkg = module.parts[0]
    for name, names in _imports(ROOT / module):
        top, *rest = name.split(".")
        if top not in PACKAGES or top == pkg:
            continue
        assert top in BELOW[pkg], f"{module} imports {name}: {pkg} sits below {top}"
        # a dunder (__version__) is public by convention; one leading underscore is private
        private = ([p for p in rest if p.startswith("_")]
                   + [n for n in names if n.startswith("_") and not (n.startswith("__") and n.endswith("__"))])
        assert not private, f"{module} imports {name} {names}: private to {top}"


def test_the_readme_layout_names_every_module():
    text = (ROOT / "README.md").read_text()
    layout = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"\b(_?[a-z0-9_]+\.py)\b", layout))
    missing = [str(m) for m in MODULES if m.name != "__init__.py" and m.name not in named]
    assert not missing, f"modules the README's layout does not name: {missing}"
    stale = sorted(n for n in named if not any(m.name == n for m in MODULES) and not (ROOT / "scripts" / n).exists()
                   and not (ROOT / "tests" / n).exists())
    assert not stale, f"the README's layout names modules that do not exist: {stale}"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the modules of the four packages it imports, anywhere in it (a lazy import inside
    a function and one under ``if TYPE_CHECKING:`` count). ``from pkg import name`` is an edge to
    the submodule ``pkg.name`` where there is one, else to ``pkg`` (its ``__init__``)."""
    names = {_module_name(ROOT / m): ROOT / m for m in MODULES}
    graph: dict[str, set[str]] = {}
    for mod, path in names.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                for a in node.names:
                    parts = a.name.split(".")
                    found = [".".join(parts[:i]) for i in range(len(parts), 0, -1) if ".".join(parts[:i]) in names]
                    edges.update(found[:1])
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for a in node.names:
                    if f"{target}.{a.name}" in names:
                        edges.add(f"{target}.{a.name}")
                    elif target in names:
                        edges.add(target)
        edges.discard(mod)                            # a self-edge is no circle
        graph[mod] = edges
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_finds_a_circle():
    # the check itself: a circle through a lazy import, one through a package's __init__
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"d", "a"}}) == [["a", "b", "c"]]
    graph = _import_graph()
    assert "pendulum_rig" in graph and "pendulum_rig.trial" in graph["pendulum_rig"]
    assert {"mhe.online._estimator", "mhe.horizon"} <= graph["mhe.online._stream"]   # relative imports resolved
    assert "pendulum_rig._ezc3d_child" in graph["pendulum_rig.c3d"]  # `from . import x` in a function


def test_no_import_circle_between_modules():
    # issue 23: a module imports only modules that do not import it back, at module level or inside
    # a function; a submodule importing its own package's __init__ (which imports it) is a circle
    circles = _circles(_import_graph())
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)


#: Issue 23: beyond this a function does more than one step (``def`` to its last line, docstring included).
MAX_FUNCTION_LINES = 100


def test_no_library_function_is_over_100_lines():
    long = []
    for module in MODULES:
        for node in ast.walk(ast.parse((ROOT / module).read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{module}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions over 100 lines: " + "; ".join(long)
