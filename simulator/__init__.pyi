"""The names of :mod:`simulator` (the lazy face of ``__init__.py`` reads them from here)."""
from .physics import FemMesh, MembraneFem, disk_fem_mesh
from .scene import ROBUSTNESS_MATRIX, SIM_PRESETS, TEXTURED_LOOKS, SimPreset, sim_preset
from .simulate import RENDER_SUPERSAMPLING, build_scene, marker_visibility, run_physics, simulate_recording
from .tracks import write_fundamental_mode_tracks

__all__ = ['FemMesh', 'MembraneFem', 'RENDER_SUPERSAMPLING', 'ROBUSTNESS_MATRIX', 'SIM_PRESETS', 'SimPreset', 'TEXTURED_LOOKS', 'build_scene', 'disk_fem_mesh', 'marker_visibility', 'run_physics', 'sim_preset', 'simulate_recording', 'write_fundamental_mode_tracks']
