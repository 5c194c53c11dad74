"""Packages whose public names are imported on first use (PEP 562).

``estimator``, ``app`` and ``simulator`` list where each of their names lives and import it
when it is first asked for, so that importing one of them (and starting the ``membrane``
command) does not load every submodule and its dependencies (scipy, numba, OpenCV, viser).
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["lazy_names"]


def lazy_names(package: str, where: dict[str, str]):
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``, whose names ``where``
    maps to the submodule that defines each; a name is imported once, then kept."""
    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__
