"""Synthetic stereo recordings of a pulsating membrane with ground truth.

A package beside :mod:`vision`, not part of it: P1 finite-element physics
(:mod:`simulator.physics`), the scene (cameras, excitation, markers, instruments:
:mod:`simulator.scene`), ray-cast rendering through OpenCV's camera model
(:mod:`simulator.render`) and the recording writer (:mod:`simulator.simulate`). It writes the
recording format of :mod:`formats` and ``calibration.yaml`` through :mod:`vision.calibration`.
"""

from .physics import FemMesh, MembraneFem, disk_fem_mesh
from .scene import ROBUSTNESS_MATRIX, SIM_PRESETS, SimPreset, sim_preset
from .simulate import RENDER_SUPERSAMPLING, build_scene, marker_visibility, run_physics, simulate_recording

__all__ = ["FemMesh", "MembraneFem", "RENDER_SUPERSAMPLING", "ROBUSTNESS_MATRIX", "SIM_PRESETS", "SimPreset", "build_scene",
           "disk_fem_mesh", "marker_visibility", "run_physics", "sim_preset", "simulate_recording"]
