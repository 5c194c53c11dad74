"""Synthetic stereo recordings of a pulsating membrane with ground truth.

A package beside :mod:`vision`, not part of it: P1 finite-element physics
(:mod:`simulator.physics`), the scene (cameras, excitation, markers, instruments:
:mod:`simulator.scene`), ray-cast rendering through OpenCV's camera model
(:mod:`simulator.render`) and the recording writer (:mod:`simulator.simulate`); closed-form
tracks files (:mod:`simulator.tracks`). It writes the
recording format of :mod:`formats` and ``calibration.yaml`` through :mod:`formats.calibration`.
The package's names are imported on first use.
"""

from __future__ import annotations

from formats.lazy import lazy_names

#: Where each public name lives (imported on first use: the command starts without scipy).
_WHERE = {
    "FemMesh": "physics", "MembraneFem": "physics", "RENDER_SUPERSAMPLING": "simulate", "ROBUSTNESS_MATRIX": "scene",
    "SIM_PRESETS": "scene", "SimPreset": "scene", "build_scene": "simulate", "disk_fem_mesh": "physics",
    "marker_visibility": "simulate", "run_physics": "simulate", "sim_preset": "scene",
    "simulate_recording": "simulate", "write_fundamental_mode_tracks": "tracks",
}

__all__ = [
    "FemMesh", "MembraneFem", "RENDER_SUPERSAMPLING", "ROBUSTNESS_MATRIX", "SIM_PRESETS", "SimPreset",
    "build_scene", "disk_fem_mesh", "marker_visibility", "run_physics", "sim_preset", "simulate_recording",
    "write_fundamental_mode_tracks",
]

__getattr__, __dir__ = lazy_names(__name__, _WHERE)
