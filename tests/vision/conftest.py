"""Fixtures of the vision tests: a ray-cast textured membrane and its texture map."""

import pytest

from vision.texture_map import build_texture_map

from ._textured import bump, render, rig, texture


@pytest.fixture(scope="module")
def scene():
    cal, frame = rig()
    alb = texture(seed=4)
    frames = [(render(cal, frame, bump(a), alb, "left", noise=1.0, seed=i),
               render(cal, frame, bump(a), alb, "right", noise=1.0, seed=i + 50)) for i, a in enumerate((0.0, 2.0, -1.5))]
    tmap = build_texture_map(cal, frame, frames)
    return cal, frame, alb, tmap
