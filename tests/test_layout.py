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
MODULES = sorted(p.relative_to(ROOT) for pkg in PACKAGES for p in (ROOT / pkg).glob("*.py"))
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
