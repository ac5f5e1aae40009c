"""The public namespace: subpackages import as such, every public name is listed and documented."""

import importlib
import inspect
import re
import types
from pathlib import Path

import hpjax

API_DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"
SUBPACKAGES = ("estimate", "io", "mask", "render", "sensor", "servo", "track")


def test_subpackages_are_modules():
    for name in SUBPACKAGES:
        module = importlib.import_module(f"hpjax.{name}")
        assert isinstance(module, types.ModuleType)
        assert getattr(hpjax, name) is module  # no function shadows its package
    assert callable(hpjax.render_image) and callable(hpjax.estimate_phase)
    assert hpjax.estimate.STATUS_NAMES and hpjax.estimate.with_band_window
    assert hpjax.io.read_image is not None  # hpjax.io after a plain `import hpjax`


def test_no_stray_names():
    public = {n for n in vars(hpjax) if not n.startswith("_")}
    modules = {n for n in public if isinstance(getattr(hpjax, n), types.ModuleType)}
    listed = set(hpjax.__all__) - {"__version__"}
    assert public - modules == listed - modules, "names exported but not in __all__ (or back)"
    assert set(SUBPACKAGES) <= listed
    # submodules Python binds on import (hpjax.layout, hpjax.cli once a test imported it) and
    # the run-time type checker of the strict test set-up are the only other modules
    stray = {n for n in modules - listed
             if not getattr(hpjax, n).__name__.startswith("hpjax.")} - {"jaxtyping"}
    assert not stray, f"unexpected modules in the namespace: {sorted(stray)}"


def test_every_public_name_is_documented():
    text = API_DOC.read_text(encoding="utf-8")
    documented = set(re.findall(r"`hpjax\.(\w+)", text))
    missing = sorted(set(hpjax.__all__) - {"__version__"} - documented)
    assert not missing, f"not in docs/api.md: {missing}"
    for name in hpjax.__all__:
        obj = getattr(hpjax, name)
        if inspect.isclass(obj) or inspect.isfunction(obj) or isinstance(obj, types.ModuleType):
            assert (obj.__doc__ or "").strip(), f"hpjax.{name} has no docstring"
