"""The headless pipeline: a run plan resolved once, then run over a recording or tracks.

This is what ``membrane run``, ``membrane evaluate``, the app's session, sweeps and the
benchmarks drive; it imports no GUI code, so tests run it directly.

- :mod:`app.pipeline.plan`: :class:`RunOptions` (what the user said), :class:`InputFacts`
  (what the input is), :func:`resolve_plan` into a :class:`RunPlan`, and every policy a run
  has (defaults, frequencies, static states, measurement count, horizons, skip);
- :mod:`app.pipeline.run`: marker geometry, the runs over tracks and recordings, the results.

The package's names are imported on first use (``lazy_loader``, from ``__init__.pyi``), so that
the ``membrane`` command starts without scipy, numba, OpenCV and viser.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach_stub(__name__, __file__)
