"""Small synthetic inputs shared by tests of several packages."""

from simulator.tracks import write_fundamental_mode_tracks as write_synthetic_tracks

__all__ = ["write_synthetic_tracks"]
