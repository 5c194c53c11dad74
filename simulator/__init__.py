"""Synthetic stereo recordings of a pulsating membrane with ground truth.

A package beside :mod:`vision`, not part of it: P1 finite-element physics
(:mod:`simulator.physics`), the scene (cameras, excitation, markers, instruments:
:mod:`simulator.scene`), ray-cast rendering through OpenCV's camera model
(:mod:`simulator.render`) and the recording writer (:mod:`simulator.simulate`); closed-form
tracks files (:mod:`simulator.tracks`). It writes the
recording format of :mod:`formats` and ``calibration.yaml`` through :mod:`formats.calibration`.

The package's names are imported on first use (``lazy_loader``, from ``__init__.pyi``), so that
the ``membrane`` command starts without scipy, numba, OpenCV and viser.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach_stub(__name__, __file__)
