"""Names imported on first use (formats/lazy.py): a package's names resolve to the submodule's
objects, only when asked for, and an unknown name is a clear AttributeError."""

import subprocess
import sys

import pytest


def test_a_lazy_name_is_the_submodules_object_and_unknown_names_are_refused():
    import estimator
    import estimator.config

    assert estimator.ModelParams is estimator.config.ModelParams
    assert "ModelParams" in dir(estimator) and "run_filter" in dir(estimator)
    with pytest.raises(AttributeError, match="has no attribute 'nonsense'"):
        estimator.nonsense  # noqa: B018


def test_importing_the_package_loads_no_submodule_until_a_name_is_used():
    code = ("import sys, estimator, app, app.pipeline; "
            "before = {m for m in ('estimator.kernel', 'estimator.run', 'app.pipeline.run', 'scipy') if m in sys.modules}; "
            "estimator.run_filter; after = 'estimator.run' in sys.modules; print(sorted(before), after)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[] True", out
