"""Model-based motion estimation of a circular elastic membrane (Bader et al., Sections III-IV).

numpy and scipy (and numba for the compiled kernels); knows nothing of images or browsers. The
package is cut into rooms by role, each importing only the rooms below it:

- :mod:`estimator.model`: the model's parameters, the Bessel eigenmodes and collocation
  (Eqs. (5)-(14)), the excitation's Fourier series and the exact discretisation;
- :mod:`estimator.filter`: the Kalman filter's steps, the compiled kernels, the step object
  :class:`MembraneEstimator` (predict, update, read out) and the frame loops' two backends;
- :mod:`estimator.online`: what a run decides while it runs: the fundamentals found from the
  measurements, the material identified, the span re-filtered (:class:`Acquisition`);
- :mod:`estimator.run`: a whole run (:func:`run_filter`), its predictions ahead and ``locked``,
  the RTS smoother, the calibration of the reported sigma;
- :mod:`estimator.points`: the point model of tracks without a rim (3-D positions) and its fit;
- :mod:`estimator.fit`: maximum-likelihood identification and order selection.

Usage::

    from estimator import ModelParams, run_filter
    config = ModelParams().build(marker_r_mm, marker_phi)
    run = run_filter(config, t, measured_mm, horizons_s=(0.05, 0.1))

The package's names are imported on first use (``lazy_loader``, from ``__init__.pyi``), so that
the ``membrane`` command starts without scipy and numba.
"""

import lazy_loader as lazy

__getattr__, __dir__, __all__ = lazy.attach_stub(__name__, __file__)
