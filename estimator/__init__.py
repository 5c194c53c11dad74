"""Model-based motion estimation of a circular elastic membrane (Bader et al., Sections III-IV).

numpy and scipy only; knows nothing of images or browsers.
"""

from .config import METHODS, PAPER_N_MEASUREMENT, PRESETS, MembraneConfig, choose_measurement_markers, preset
from .dynamics import MembraneDynamics, van_loan
from .estimator import MembraneEstimator, StepReport
from .excitation import SlidingFourierFit, coefficients_to_state, fourier_design, oscillator_bank, state_to_coefficients
from .model import CollocationSystem, ModalBasis, bessel_zeros, collocation_system, disk_mesh, excitation_shapes

__all__ = [
    "METHODS",
    "PAPER_N_MEASUREMENT",
    "PRESETS",
    "CollocationSystem",
    "MembraneConfig",
    "MembraneDynamics",
    "MembraneEstimator",
    "ModalBasis",
    "SlidingFourierFit",
    "StepReport",
    "bessel_zeros",
    "choose_measurement_markers",
    "coefficients_to_state",
    "collocation_system",
    "disk_mesh",
    "excitation_shapes",
    "fourier_design",
    "oscillator_bank",
    "preset",
    "state_to_coefficients",
    "van_loan",
]
