"""Every docstring example in the package runs and prints what it says (doctest)."""

import doctest
import enum
import importlib
import pkgutil

import pytest

import steer_torchrl

MODULES = sorted(
    m.name
    for m in pkgutil.walk_packages(steer_torchrl.__path__, "steer_torchrl.")
    if not m.name.endswith("__main__")
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in finder.find(module, name):  # globals: a copy of the module's
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


def test_the_public_api_has_examples():
    """docs/python-api.md's promise: each public class and function says how it is used."""
    missing = []
    for name in ("steer_torchrl.transforms", "steer_torchrl.models", "steer_torchrl.data"):
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", []):
            obj = getattr(module, attr)
            if isinstance(obj, type) and issubclass(obj, (BaseException, enum.Enum)):
                continue  # errors and warnings are raised, enums named: nothing to show
            if callable(obj) and ">>>" not in (obj.__doc__ or ""):
                missing.append(f"{name}.{attr}")
    assert not missing, f"public API without an example: {missing}"
