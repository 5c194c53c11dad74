"""The app's colours and geometry helpers (app/viewer/drawing.py): the quaternion rotates as the
matrix does (Hamilton's product, written here), the ramps' ends, the colour bar's gradient."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.viewer.drawing import DIVERGING, SEQUENTIAL, band_colors, colorbar, rot_to_wxyz, set_points


def _rotate(q, v):
    """v rotated by the unit quaternion q = (w, x, y, z): q v q* by Hamilton's product."""
    w, x, y, z = q
    u = np.array([x, y, z])
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def test_the_quaternion_rotates_as_the_matrix():
    for R in Rotation.random(5, random_state=1).as_matrix():
        q = rot_to_wxyz(R)
        assert sum(c * c for c in q) == pytest.approx(1.0)
        for v in np.eye(3):
            np.testing.assert_allclose(_rotate(q, v), R @ v, atol=1e-12)


def test_the_ramps_run_blue_white_red_and_pale_to_dark():
    c = band_colors(3)
    assert c[0][2] > c[0][0] and c[-1][0] > c[-1][2] and min(c[1]) >= 240      # blue, white, red
    assert DIVERGING.shape == SEQUENTIAL.shape == (256, 3) and DIVERGING.dtype == np.uint8
    assert SEQUENTIAL[0].astype(int).sum() > SEQUENTIAL[-1].astype(int).sum()   # pale to dark


def test_the_colour_bar_is_the_map_and_set_points_skips_empty_to_empty():
    img = colorbar(DIVERGING, -2.0, 2.0, "deflection [mm]", width=300)
    assert img.shape == (54, 300, 3)
    np.testing.assert_array_equal(img[10, 10], DIVERGING[0])
    np.testing.assert_array_equal(img[10, 289], DIVERGING[255])
    handle = SimpleNamespace(points=np.zeros((0, 3)))
    empty = handle.points
    set_points(handle, np.zeros((0, 3)))
    assert handle.points is empty                            # empty stays empty: nothing sent
    set_points(handle, np.ones((2, 3)))
    assert handle.points.shape == (2, 3)


def test_the_glb_mesh_reads_back_in_trimesh_as_the_mesh_it_was_made_of():
    import io

    import trimesh

    from app.viewer.drawing import glb_mesh

    rng = np.random.default_rng(0)
    v = rng.normal(size=(37, 3)).astype(np.float32)
    f = rng.integers(0, 37, size=(50, 3))
    c = rng.integers(0, 256, size=(37, 4)).astype(np.uint8)
    scene = trimesh.load(io.BytesIO(glb_mesh(v, f, c)), file_type="glb", process=False)
    (mesh,) = scene.geometry.values()
    np.testing.assert_array_equal(mesh.vertices, v.astype(np.float64))
    np.testing.assert_array_equal(mesh.faces, f)
    np.testing.assert_array_equal(mesh.visual.vertex_colors, c)
    ours = trimesh.Trimesh(v, f, vertex_colors=c, process=False).export(file_type="glb")
    theirs = trimesh.load(io.BytesIO(ours), file_type="glb", process=False)
    (ref,) = theirs.geometry.values()                  # trimesh's own export reads back the same
    np.testing.assert_array_equal(ref.vertices, mesh.vertices)
    np.testing.assert_array_equal(ref.visual.vertex_colors, mesh.visual.vertex_colors)
    with pytest.raises(ValueError, match="face refers to vertex 37"):
        glb_mesh(v, np.array([[0, 1, 37]]), c)
    with pytest.raises(ValueError, match="rgba"):
        glb_mesh(v, f, c[:, :3])
