"""The public surface: every name a package exports has a numpydoc docstring, and no public verb
swallows an unknown keyword argument."""

import importlib
import inspect

import pytest

PACKAGES = ("pendulum_rig", "identification", "mhe", "mhe.batch", "mhe.online", "pendulum_mhe")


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


VERBS = [(n, obj) for n, obj in PUBLIC if inspect.isfunction(obj)]


@pytest.mark.parametrize("name, f", VERBS, ids=[n for n, _ in VERBS])
def test_a_misspelt_option_is_a_type_error_naming_it(name, f):
    # every public verb: its data positional, a misspelt option refused by name before any work
    required = [p for p in inspect.signature(f).parameters.values()
                if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty]
    with pytest.raises(TypeError, match="horizn"):
        f(*([None] * len(required)), horizn=10)


@pytest.mark.parametrize("name, f", VERBS, ids=[n for n, _ in VERBS])
def test_options_after_the_data_are_keyword_only(name, f):
    # diffrax's rule: the data positional, every option (a parameter with a default) keyword-only
    positional_defaults = [p.name for p in inspect.signature(f).parameters.values()
                           if p.kind is p.POSITIONAL_OR_KEYWORD and p.default is not p.empty]
    assert positional_defaults == [], f"{name}: options that may be passed by position: {positional_defaults}"


#: The modules' paths before mhe.batch and mhe.online (issue 23) -> where they are now.
MOVED = {"mhe.stream": "mhe.online._stream", "mhe.lsl": "mhe.online._lsl", "mhe.study": "mhe.batch._study",
         "mhe.batch_report": "mhe.batch._report"}


def test_the_paths_before_the_sub_packages_still_import_the_same_objects():
    import subprocess
    import sys

    for old, new in MOVED.items():
        assert importlib.import_module(old) is importlib.import_module(new)
    for pkg in ("mhe.batch", "mhe.online"):
        mod, top = importlib.import_module(pkg), importlib.import_module("mhe")
        for name in mod.__all__:
            if name in top.__all__:
                assert getattr(top, name) is getattr(mod, name), f"{pkg}.{name}"
    # in a fresh interpreter (``mhe.batch`` as an attribute of mhe is the function, as before: the
    # package through importlib), with nothing of mhe imported before: the old paths of today's scripts
    code = ("from mhe.stream import LatePolicy, stream; from mhe.lsl import replay; from mhe.study import parse_vary; "
            "from mhe.batch_report import write_batch_report; import importlib; "
            "o, b = importlib.import_module('mhe.online'), importlib.import_module('mhe.batch'); "
            "assert LatePolicy is o.LatePolicy and replay is o.replay and parse_vary is b.parse_vary")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
