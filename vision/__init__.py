"""Stereo vision: recordings, calibration, marker detection, stereo matching, rim, tracking.

numpy, scipy, OpenCV and numba (the search windows' compiled pass, :mod:`vision.windows`), plus
the file formats of :mod:`formats`; never imports the estimator (predictions come in as plain
arrays). The simulator that makes synthetic recordings is the separate package
:mod:`simulator`.

The package's names are imported on first use (``lazy_loader``, from ``__init__.pyi``), so that
the ``membrane`` command starts without scipy, numba, OpenCV and viser.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach_stub(__name__, __file__)
