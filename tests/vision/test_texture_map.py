"""The texture map (vision/texture_map.py) on a ray-cast textured membrane (tests/vision/_textured.py): the
points kept, their reference textures, and a plain surface refused saying how much was trackable."""

import numpy as np
import pytest

from vision.texture_map import TextureTooWeak, build_texture_map, reference_textures, texture_grid

from ._textured import bump, render, rig, texture


def test_the_map_keeps_the_textured_membrane(scene):
    cal, frame, alb, tmap = scene
    grid = texture_grid(frame)
    assert tmap.candidates == len(grid) and len(tmap) >= 0.9 * len(grid)
    assert np.all(np.hypot(*tmap.xy_mm.T) <= 0.85 * frame.radius_mm + 1e-9)
    assert np.allclose(tmap.reference.mean(axis=1), 0, atol=1e-9)


def test_references_leave_out_what_an_instrument_showed(scene):
    """A point under a dark rod in two of five frames: its reference is the membrane's texture (the
    frames that agree with the median), not a blend with the rod's."""
    cal, frame, alb, tmap = scene
    xy = tmap.xy_mm[:6]
    px = cal.project(frame.to_world(xy, 0.0), "right")

    def rod(uu, vv):
        return np.hypot(uu - px[0, 0], vv - px[0, 1]) < 12
    frames, clean = [], []
    for i in range(5):
        occ = rod if i in (1, 3) else None
        left = render(cal, frame, bump(0.0), alb, "left", noise=1.0, seed=20 + i)
        frames.append((left, render(cal, frame, bump(0.0), alb, "right", noise=1.0, seed=30 + i, occluder=occ)))
        clean.append((left, render(cal, frame, bump(0.0), alb, "right", noise=1.0, seed=30 + i)))
    ref = reference_textures(cal, frame, frames, xy)
    ref_clean = reference_textures(cal, frame, clean, xy)
    assert np.corrcoef(ref[0], ref_clean[0])[0, 1] > 0.97
    assert np.isfinite(ref).all()


def test_a_plain_membrane_is_refused_saying_how_much_was_trackable():
    cal, frame = rig()
    plain = texture(seed=1, contrast=0.0)
    frames = [(render(cal, frame, bump(0.5), plain, "left", noise=1.0, seed=i),
               render(cal, frame, bump(0.5), plain, "right", noise=1.0, seed=i + 9)) for i in range(3)]
    with pytest.raises(TextureTooWeak, match=r"too weak to follow: \d+ of \d+ points"):
        build_texture_map(cal, frame, frames)
