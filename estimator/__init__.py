"""Model-based motion estimation of a circular elastic membrane (Bader et al., Sections III-IV).

numpy and scipy only; knows nothing of images or browsers. The modules, in the order the
model is built:

- :mod:`estimator.config`: the model's parameters and a run's configuration;
- :mod:`estimator.model`: Bessel eigenmodes, excitation shapes, collocation (Eqs. (5)-(14));
- :mod:`estimator.excitation`: the Fourier series of the excitation and its setpoint fit;
- :mod:`estimator.frequency`: excitation frequencies from measurements;
- :mod:`estimator.dynamics`: the exact discretisation of the joined linear system;
- :mod:`estimator.kalman`: the Kalman filter's steps;
- :mod:`estimator.estimator`: the paper's ``update`` / ``estimate`` estimator;
- :mod:`estimator.run`: a whole run over the frames of a recording or tracks.
"""

from .config import (FREQUENCY_MODES, METHODS, PAPER_N_MEASUREMENT, PRESETS, MembraneConfig, ModelParams, choose_measurement_markers,
                     preset, select_measurement)
from .dynamics import MembraneDynamics, van_loan
from .estimator import MembraneEstimator, StepReport, modal_std
from .excitation import SlidingFourierFit, coefficients_to_state, fourier_design, oscillator_bank, state_to_coefficients
from .frequency import Fundamentals, dominant_omega, find_fundamentals
from .model import (EXCITATION_SHAPES, CollocationSystem, ModalBasis, bessel_zeros, collocation_system, disk_mesh,
                    excitation_shapes)
from .run import FilterRecorder, FilterRun, ahead_predictions, deflection_series, lead_source_frames, point_rows, run_filter

__all__ = [
    "EXCITATION_SHAPES", "FREQUENCY_MODES", "METHODS", "PAPER_N_MEASUREMENT", "PRESETS", "CollocationSystem", "FilterRecorder",
    "FilterRun", "MembraneConfig", "MembraneDynamics", "MembraneEstimator", "ModalBasis", "ModelParams",
    "SlidingFourierFit", "StepReport", "ahead_predictions", "bessel_zeros", "choose_measurement_markers",
    "coefficients_to_state", "collocation_system", "deflection_series", "point_rows", "disk_mesh", "dominant_omega",
    "excitation_shapes", "find_fundamentals", "Fundamentals", "fourier_design", "lead_source_frames", "modal_std", "oscillator_bank", "preset",
    "run_filter", "select_measurement", "state_to_coefficients", "van_loan",
]
