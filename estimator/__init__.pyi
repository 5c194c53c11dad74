"""The names of :mod:`estimator` (the lazy face of ``__init__.py`` reads them from here)."""
from .filter.estimator import MembraneEstimator, StepReport, modal_std
from .filter.frames import FrameRecord
from .filter.loop import run_frames
from .model.blocks import NotBlockStructured
from .model.config import (
    EXCITATION_SHAPES,
    FREQUENCY_MODES,
    METHODS,
    PAPER_N_MEASUREMENT,
    PRESETS,
    MembraneConfig,
    ModelParams,
    choose_measurement_markers,
    preset,
    select_measurement,
)
from .model.dynamics import MembraneDynamics, van_loan
from .model.excitation import (
    SlidingFourierFit,
    coefficients_to_state,
    fourier_design,
    oscillator_bank,
    state_to_coefficients,
)
from .model.modes import CollocationSystem, ModalBasis, bessel_zeros, collocation_system, disk_mesh, excitation_shapes
from .online.acquisition import Acquisition
from .online.frequency import Fundamentals, dominant_omega, find_fundamentals
from .run.calibration import InnovationScale, innovation_scale
from .run.filter_run import FilterRun, ahead_predictions, deflection_series, lead_source_frames, point_rows, run_filter
from .run.horizon import RunHistory

__all__ = [
    "Acquisition", "FrameRecord", "NotBlockStructured", "RunHistory", "run_frames", "CollocationSystem", "EXCITATION_SHAPES", "FREQUENCY_MODES", "FilterRun",
    "Fundamentals", "InnovationScale", "METHODS", "MembraneConfig", "MembraneDynamics", "MembraneEstimator", "ModalBasis",
    "ModelParams", "PAPER_N_MEASUREMENT", "PRESETS", "SlidingFourierFit", "StepReport", "ahead_predictions",
    "bessel_zeros", "choose_measurement_markers", "coefficients_to_state", "collocation_system",
    "deflection_series", "disk_mesh", "dominant_omega", "excitation_shapes", "find_fundamentals",
    "fourier_design", "innovation_scale", "lead_source_frames", "modal_std", "oscillator_bank", "point_rows", "preset",
    "run_filter", "select_measurement", "state_to_coefficients", "van_loan"
]
