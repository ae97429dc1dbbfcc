"""The public surface: every name a package exports has a numpydoc docstring, and no public verb
swallows an unknown keyword argument."""

import importlib
import inspect

import pytest

PACKAGES = ("pendulum_rig", "identification", "mhe")


def _public():
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        for name in mod.__all__:
            obj = getattr(mod, name)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                yield f"{pkg}.{name}", obj


PUBLIC = list(_public())


@pytest.mark.parametrize("name, obj", PUBLIC, ids=[n for n, _ in PUBLIC])
def test_every_public_name_has_a_numpydoc_docstring(name, obj):
    doc = inspect.getdoc(obj) or ""
    summary = doc.strip().splitlines()[0] if doc.strip() else ""
    assert summary, f"{name}: no docstring"
    if inspect.isfunction(obj):
        params = [p for p in inspect.signature(obj).parameters if p not in ("self", "cls")]
        # a function of two or more arguments documents them (numpydoc "Parameters" section)
        if len(params) >= 2:
            assert "Parameters\n----------" in doc, f"{name}: no Parameters section for {params}"


def test_no_public_verb_swallows_unknown_keywords():
    # python refuses an unknown keyword itself unless a function takes **kwargs: none does but
    # random_rig, whose overrides are SynthOptions fields, checked by name
    takes_kwargs = [n for n, obj in PUBLIC if inspect.isfunction(obj) and any(
        p.kind is inspect.Parameter.VAR_KEYWORD for p in inspect.signature(obj).parameters.values())]
    assert takes_kwargs == [], takes_kwargs
    from pendulum_rig import DataError
    from pendulum_rig.random_rig import random_rig

    with pytest.raises(DataError, match="bogus"):
        random_rig(0, bogus=1.0)


@pytest.mark.parametrize("verb, args", [
    ("mhe.estimate", 2), ("identification.identify", 1), ("mhe.report_accuracy", 3), ("mhe.with_process_noise", 2),
    ("pendulum_rig.read_trial", 1), ("pendulum_rig.read_rig", 1), ("pendulum_rig.simulate_rig", 2),
    ("mhe.preflight", 2),
])
def test_a_misspelt_option_is_a_type_error_naming_it(verb, args):
    pkg, name = verb.split(".")
    f = getattr(importlib.import_module(pkg), name)
    with pytest.raises(TypeError, match="horizn"):
        f(*([None] * args), horizn=10)
