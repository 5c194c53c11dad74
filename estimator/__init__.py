"""Model-based motion estimation of a circular elastic membrane (Bader et al., Sections III-IV).

numpy and scipy (and numba for the compiled kernel); knows nothing of images or browsers. The
modules, in the order the model is built:

- :mod:`estimator.config`: the model's parameters, their bounds, and a run's configuration;
- :mod:`estimator.model`: Bessel eigenmodes, excitation shapes, collocation (Eqs. (5)-(14));
- :mod:`estimator.excitation`: the Fourier series of the excitation and its setpoint fit;
- :mod:`estimator.frequency`: excitation frequencies from measurements;
- :mod:`estimator.dynamics`: the exact discretisation of the joined linear system;
- :mod:`estimator.kalman`: the Kalman filter's steps;
- :mod:`estimator.kernel`: the compiled (numba) structured filter kernel (predict, update, read-out);
- :mod:`estimator.kernel_run`: the whole run's compiled frame loop, with the tracked frequency's rebins;
- :mod:`estimator.estimator`: the paper's ``update`` / ``estimate`` estimator, assembled from
  :mod:`estimator.transition` (the whole state's transition), :mod:`estimator.acquisition`
  (tracked and acquired fundamentals), :mod:`estimator.setpoint` (the paper's excitation
  reconstruction) and :mod:`estimator.readout` (deflections and the excitation read out);
- :mod:`estimator.health`: the health monitor of a run (NIS, finiteness, runaway estimates);
- :mod:`estimator.horizon`: the horizon rule, ``locked`` and the fallback while not locked;
- :mod:`estimator.run`: a whole run over the frames of a recording or tracks;
- :mod:`estimator.smoother`: the RTS smoother over a run;
- :mod:`estimator.identify`: maximum-likelihood fits, standard errors, order selection;
- :mod:`estimator.simulate`: exact samples of the filter's own model (identification tests);
- :mod:`estimator.points`, :mod:`estimator.points_fit`: the point model of tracks without a rim
  (3-D positions) and its identification.

The package's names are imported on first use.
"""

from __future__ import annotations

from formats.lazy import lazy_names

#: Where each public name lives; imported on first use, so that ``import estimator`` (and the
#: ``membrane`` command's start) does not load every submodule and its dependencies.
_WHERE = {
    "CollocationSystem": "model", "EXCITATION_SHAPES": "config", "FREQUENCY_MODES": "config", "FilterRecorder": "run",
    "FilterRun": "run", "Fundamentals": "frequency", "InnovationScale": "calibration", "METHODS": "config", "MembraneConfig": "config",
    "MembraneDynamics": "dynamics", "MembraneEstimator": "estimator", "ModalBasis": "model", "ModelParams": "config",
    "PAPER_N_MEASUREMENT": "config", "PRESETS": "config", "SlidingFourierFit": "excitation",
    "StepReport": "estimator", "ahead_predictions": "run", "bessel_zeros": "model",
    "choose_measurement_markers": "config", "coefficients_to_state": "excitation", "collocation_system": "model",
    "deflection_series": "run", "disk_mesh": "model", "dominant_omega": "frequency", "excitation_shapes": "model",
    "find_fundamentals": "frequency", "fourier_design": "excitation", "innovation_scale": "calibration",
    "lead_source_frames": "run",
    "modal_std": "estimator", "oscillator_bank": "excitation", "point_rows": "run", "preset": "config",
    "run_filter": "run", "select_measurement": "config", "state_to_coefficients": "excitation",
    "van_loan": "dynamics",
}

__all__ = [
    "CollocationSystem", "EXCITATION_SHAPES", "FREQUENCY_MODES", "FilterRecorder", "FilterRun",
    "Fundamentals", "InnovationScale", "METHODS", "MembraneConfig", "MembraneDynamics", "MembraneEstimator", "ModalBasis",
    "ModelParams", "PAPER_N_MEASUREMENT", "PRESETS", "SlidingFourierFit", "StepReport", "ahead_predictions",
    "bessel_zeros", "choose_measurement_markers", "coefficients_to_state", "collocation_system",
    "deflection_series", "disk_mesh", "dominant_omega", "excitation_shapes", "find_fundamentals",
    "fourier_design", "innovation_scale", "lead_source_frames", "modal_std", "oscillator_bank", "point_rows", "preset",
    "run_filter", "select_measurement", "state_to_coefficients", "van_loan"
]

__getattr__, __dir__ = lazy_names(__name__, _WHERE)
