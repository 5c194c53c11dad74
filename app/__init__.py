"""The headless pipeline, the evaluation, the app session, the viewer and the ``membrane`` command.

- :mod:`app.pipeline`: the run plan (:mod:`app.pipeline.plan`: every policy of a run, decided
  once) and runs over tracks and recordings (:mod:`app.pipeline.run`), results files;
- :mod:`app.points`: the point model (tracks without a rim) in the pipeline;
- :mod:`app.evaluation`: metrics, 3-D errors, baselines and the report of ``membrane evaluate``;
- :mod:`app.session`: the app's headless state (cached tracking, background re-runs);
- :mod:`app.viewer` (a package: scene, timeline, plots, panel, and the viser patches),
  :mod:`app.export`, :mod:`app.load`: the viser app, its playback export and a websocket load
  generator (the modules that import viser);
- :mod:`app.sweep`: sweeps on Dask;
- :mod:`app.cli`: the ``membrane`` command (a package: parser, shared options, one module per
  command group); :mod:`app.sample`: the sample recording.

The package's names are imported on first use (``lazy_loader``, from ``__init__.pyi``), so that
the ``membrane`` command starts without scipy, numba, OpenCV and viser.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach_stub(__name__, __file__)
