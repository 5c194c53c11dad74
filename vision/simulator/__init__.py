"""Synthetic stereo recordings of a pulsating membrane with ground truth (see ``simulate.py``)."""

from .physics import FemMesh, MembraneFem, disk_fem_mesh
from .scene import PRESETS, SimPreset, preset
from .simulate import build_scene, marker_visibility, simulate_recording

__all__ = ["FemMesh", "MembraneFem", "PRESETS", "SimPreset", "build_scene", "disk_fem_mesh", "marker_visibility",
           "preset", "simulate_recording"]
