"""The texture tracker's compiled core against OpenCV's projection and scipy's interpolation."""

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from vision.patches import Projector, masked_ncc, ncc_sweep, patch_offsets, sample_side, standardised

from ._textured import render, rig, texture


def _setup(n_points=60):
    cal, frame = rig()
    rng = np.random.default_rng(1)
    xy = rng.uniform(-35, 35, (n_points, 2))
    offsets = patch_offsets(cal, frame, 4)
    return cal, frame, xy, offsets, Projector(cal, frame, xy, offsets, 10.0, 1.0)


def _bilinear(img, px):
    """scipy's order-1 interpolation at pixels (K, 2) (x, y)."""
    return map_coordinates(img.astype(float), [px[:, 1], px[:, 0]], order=1)


def test_patch_samples_are_a_pixel_apart():
    cal, frame = rig()
    off = patch_offsets(cal, frame, 3)
    assert off.shape == (49, 2)
    X = frame.to_world(off, 0.0)
    px = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.K1, cal.D1)[0].reshape(-1, 2)
    step = np.linalg.norm(px[1] - px[0])
    assert 0.85 < step < 1.15


def test_tables_interpolate_opencvs_projection_between_nodes():
    cal, frame, xy, off, proj = _setup(8)
    rvec = cv2.Rodrigues(cal.R)[0]
    for u in (-3.37, 0.0, 0.5, 6.91):
        pl, pr = proj.centre(np.full(len(xy), u), int(np.argmin(np.hypot(*off.T))))
        X = frame.to_world(xy, u)
        ref_l = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.K1, cal.D1)[0].reshape(-1, 2)
        ref_r = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cal.T, cal.K2, cal.D2)[0].reshape(-1, 2)
        assert np.abs(pl - ref_l).max() < 1e-3 and np.abs(pr - ref_r).max() < 1e-3


def test_sweep_equals_scipy_samples_and_numpys_correlation():
    cal, frame, xy, off, proj = _setup(60)
    alb = texture(seed=2)
    left = render(cal, frame, lambda x, y: 0 * x + 1.2, alb, "left").astype(np.float32)
    right = render(cal, frame, lambda x, y: 0 * x + 1.2, alb, "right").astype(np.float32)
    left[150:160, 150:160] = 255                                 # saturated: left out of the correlation
    cand = np.array([[0.3, 1.2, 2.9]] * len(xy))
    ncc = np.full(cand.shape, -2.0)
    valid = np.zeros(cand.shape)
    ncc_sweep(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, cand, np.full(len(xy), 3, np.int64), 250.0,
              ncc, valid)
    rvec = cv2.Rodrigues(cal.R)[0]
    for i in range(0, len(xy), 7):
        for c in range(3):
            X = frame.to_world(xy[i] + off, cand[i, c])
            pl = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.K1, cal.D1)[0].reshape(-1, 2)
            pr = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cal.T, cal.K2, cal.D2)[0].reshape(-1, 2)
            a, b = _bilinear(left, pl), _bilinear(right, pr)
            near = [img[np.floor(p[:, 1]).astype(int) + dy, np.floor(p[:, 0]).astype(int) + dx]
                    for img, p in ((left, pl), (right, pr)) for dy in (0, 1) for dx in (0, 1)]
            keep = np.all([v < 250 for v in near], axis=0)
            assert valid[i, c] == keep.mean()
            # (the tables interpolate the projection between 1 mm nodes: below a thousandth of a pixel)
            assert abs(ncc[i, c] - np.corrcoef(a[keep], b[keep])[0, 1]) < 1e-3
    # the right deflection correlates best
    assert (ncc.argmax(axis=1) == 1).mean() > 0.95


def test_sample_side_and_masked_correlation():
    cal, frame, xy, off, proj = _setup(20)
    alb = texture(seed=3)
    img = render(cal, frame, lambda x, y: 0 * x - 0.8, alb, "right").astype(np.float32)
    u = np.linspace(-2, 2, len(xy))
    vals, mask = sample_side(proj, img, 1, u, 250.0)
    rvec = cv2.Rodrigues(cal.R)[0]
    for i in (0, 9, 19):
        X = frame.to_world(xy[i] + off, u[i])
        pr = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cal.T, cal.K2, cal.D2)[0].reshape(-1, 2)
        assert np.abs(vals[i] - _bilinear(img, pr)).max() < 0.02     # (1e-3 px of table interpolation)
    assert mask.all()
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 40)), rng.normal(size=(5, 40))
    m = rng.uniform(size=(5, 40)) < 0.7
    r = masked_ncc(a, b, m)
    for k in range(5):
        assert abs(r[k] - np.corrcoef(a[k, m[k]], b[k, m[k]])[0, 1]) < 1e-12
    z = standardised(a, m)
    assert np.allclose([z[k, m[k]].mean() for k in range(5)], 0) and np.allclose([z[k, m[k]].std() for k in range(5)], 1)


def test_reference_scores_and_coherence_equal_numpy():
    from vision.patches import coherent, reference_scores

    rng = np.random.default_rng(5)
    vals, ref = rng.normal(size=(30, 49)), rng.normal(size=(30, 49))
    ref[::3] = vals[::3] + 0.3 * ref[::3]
    mask = rng.uniform(size=vals.shape) < 0.9
    quarter = rng.integers(0, 4, 49)
    out = reference_scores(vals, ref, mask, quarter)
    for i in range(30):
        assert abs(out[i, 0] - np.corrcoef(vals[i, mask[i]], ref[i, mask[i]])[0, 1]) < 1e-12
        for q in range(4):
            m = mask[i] & (quarter == q)
            assert abs(out[i, 1 + q] - np.corrcoef(vals[i, m], ref[i, m])[0, 1]) < 1e-12
    innov = rng.normal(0, 0.1, 40)
    innov[7] = 3.0                                        # one far from its neighbours
    good = rng.uniform(size=40) < 0.8
    good[7] = True
    nb = np.array([[(i + k) % 40 for k in (-2, -1, 1, 2, 3)] for i in range(40)])
    ok = coherent(innov, good, nb, 0.5)
    for i in range(40):
        d = innov[[j for j in nb[i] if good[j]]]
        expect = True
        if good[i] and d.size >= 3:
            med = np.median(d)
            expect = abs(innov[i] - med) <= max(0.5, 4 * 1.4826 * np.median(np.abs(d - med)))
        assert ok[i] == expect
    assert not ok[7]


def test_the_compiled_passes_equal_their_python():
    from vision import patches

    cal, frame, xy, off, proj = _setup(12)
    alb = texture(seed=6)
    left = render(cal, frame, lambda x, y: 0 * x + 0.4, alb, "left").astype(np.float32)
    right = render(cal, frame, lambda x, y: 0 * x + 0.4, alb, "right").astype(np.float32)
    cand = np.tile(np.linspace(-1, 2, 5), (len(xy), 1))
    outs = []
    for fn in (patches._ncc_sweep, patches._ncc_sweep_py):
        ncc, valid = np.full(cand.shape, -2.0), np.zeros(cand.shape)
        fn(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, cand, np.full(len(xy), 5, np.int64), 250.0, ncc,
           valid)
        outs.append((ncc, valid))
    assert np.allclose(outs[0][0], outs[1][0], atol=1e-12) and np.array_equal(outs[0][1], outs[1][1])
