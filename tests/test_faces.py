"""The packages' lazy faces (``lazy_loader`` reading each ``__init__.pyi``): a package's name is the
defining module's object, loaded only when asked for; an unknown name is a clear AttributeError."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FACES = ("estimator", "app", "app.pipeline", "simulator", "vision")


@pytest.mark.parametrize("package", FACES)
def test_every_name_of_a_face_is_its_modules_object(package):
    pkg = importlib.import_module(package)
    stub = (ROOT / package.replace(".", "/") / "__init__.pyi").read_text()
    assert pkg.__all__, package
    for name in pkg.__all__:
        obj = getattr(pkg, name)
        assert f"{name}" in stub
        owner = getattr(obj, "__module__", None)
        if owner is not None and isinstance(obj, type):
            assert owner.startswith(package), (package, name, owner)
    with pytest.raises(AttributeError, match="nonsense"):
        pkg.nonsense  # noqa: B018


def test_importing_a_face_loads_no_submodule_until_a_name_is_used():
    code = ("import sys, estimator, app, app.pipeline; "
            "before = {m for m in ('estimator.filter.kernel', 'estimator.run.filter_run', 'app.pipeline.run', 'scipy') "
            "if m in sys.modules}; "
            "estimator.run_filter; after = 'estimator.run.filter_run' in sys.modules; print(sorted(before), after)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[] True", out
