"""Patches of the membrane, projected into both images and correlated: the texture tracker's
compiled core (:mod:`vision.texture`).

A patch is a square grid of points in the membrane plane around ``(x, y)``, about one pixel apart
in the images (:func:`patch_offsets`). :class:`Projector` holds every sample's pixel in both
cameras at deflection nodes ``node_step_mm`` apart (OpenCV's ``projectPoints``, distortion
included) and interpolates linearly between them: a point moving 1 mm along the normal projects
onto a line to well below a thousandth of a pixel. :func:`ncc_sweep` correlates the left and right
samples of every point at candidate deflections in one compiled pass (numba), leaving out samples
saturated in either image; :func:`sample_side` reads one image's samples at given deflections.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from formats import MembraneFrame
from formats.calibration import StereoCalibration

__all__ = ["patch_offsets", "Projector", "ncc_sweep", "sample_side", "masked_ncc", "standardised", "reference_scores",
           "coherent"]


def patch_offsets(cal: StereoCalibration, frame: MembraneFrame, half: int) -> np.ndarray:
    """Offsets (S, 2), mm in the membrane plane, of a patch's samples: a square grid about one
    pixel apart in the left image at the membrane's centre."""
    depth = float(np.linalg.norm(frame.center_mm))
    f = 0.5 * (cal.K1[0, 0] + cal.K1[1, 1])
    step = depth / f
    g = np.arange(-half, half + 1) * step
    gx, gy = np.meshgrid(g, g)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _node_py(u, u0, du, U):
    """The table node below deflection ``u`` and the weight of the one above."""
    x = (u - u0) / du
    j = int(np.floor(x))
    if j < 0:
        j = 0
    if j > U - 2:
        j = U - 2
    return j, x - j


def _bilinear_py(img, tab, i, s, j, w, saturated):
    """The bilinear sample of ``img`` at sample ``s`` of point ``i`` (its pixel interpolated between
    nodes ``j`` and ``j + 1`` with weight ``w``), and whether it is valid: inside the image and no
    pixel of its footprint at or above ``saturated``."""
    H, W = img.shape[0], img.shape[1]
    px = (1.0 - w) * tab[i, s, j, 0] + w * tab[i, s, j + 1, 0]
    py = (1.0 - w) * tab[i, s, j, 1] + w * tab[i, s, j + 1, 1]
    ix = int(np.floor(px))
    iy = int(np.floor(py))
    if ix < 0 or iy < 0 or ix >= W - 1 or iy >= H - 1:
        return 0.0, False
    fx = px - ix
    fy = py - iy
    a00 = img[iy, ix]
    a01 = img[iy, ix + 1]
    a10 = img[iy + 1, ix]
    a11 = img[iy + 1, ix + 1]
    if a00 >= saturated or a01 >= saturated or a10 >= saturated or a11 >= saturated:
        return 0.0, False
    return (1 - fy) * ((1 - fx) * a00 + fx * a01) + fy * ((1 - fx) * a10 + fx * a11), True


def _ncc_sweep_py(left, right, tab_l, tab_r, u0, du, cand, n_cand, saturated, out_ncc, out_valid):
    """NCC of the left and right samples of every point ``i`` at its candidate deflections
    ``cand[i, :n_cand[i]]``. ``tab_*`` (N, S, U, 2): each sample's pixel at the nodes ``u0 + j du``.
    Writes ``out_ncc`` (N, C) (-2 where nothing was valid) and ``out_valid`` (N, C), the fraction of
    samples used."""
    N, S, U = tab_l.shape[0], tab_l.shape[1], tab_l.shape[2]
    for i in range(N):
        for c in range(n_cand[i]):
            j, w = _node(cand[i, c], u0, du, U)
            sl = 0.0
            sr = 0.0
            sll = 0.0
            srr = 0.0
            slr = 0.0
            n = 0
            for s in range(S):
                a, ok = _bilinear(left, tab_l, i, s, j, w, saturated)
                if not ok:
                    continue
                b, ok = _bilinear(right, tab_r, i, s, j, w, saturated)
                if not ok:
                    continue
                sl += a
                sr += b
                sll += a * a
                srr += b * b
                slr += a * b
                n += 1
            out_valid[i, c] = n / S
            if n < 3:
                out_ncc[i, c] = -2.0
                continue
            vl = sll - sl * sl / n
            vr = srr - sr * sr / n
            if vl <= 1e-9 or vr <= 1e-9:
                out_ncc[i, c] = -2.0
                continue
            out_ncc[i, c] = (slr - sl * sr / n) / np.sqrt(vl * vr)


def _sample_py(img, tab, u0, du, u, out, mask, saturated):
    """Bilinear samples (N, S) of every point's patch at deflection ``u`` (N,); ``mask`` False
    where outside the image or saturated."""
    N, S, U = tab.shape[0], tab.shape[1], tab.shape[2]
    for i in range(N):
        j, w = _node(u[i], u0, du, U)
        for s in range(S):
            out[i, s], mask[i, s] = _bilinear(img, tab, i, s, j, w, saturated)


def _ref_scores_py(vals, ref, mask, quarter, out):
    """Per point, the NCC of its samples ``vals`` (N, S) with its reference ``ref`` (N, S) over the
    valid samples ``mask``: over the whole patch (``out[:, 0]``) and over each of its four quarters
    (``out[:, 1:5]``, ``quarter`` (S,) numbering each sample's, 0-3); -1 where fewer than 3 samples."""
    N, S = vals.shape
    for i in range(N):
        for q in range(5):
            sa = 0.0
            sb = 0.0
            saa = 0.0
            sbb = 0.0
            sab = 0.0
            n = 0
            for s in range(S):
                if not mask[i, s] or (q > 0 and quarter[s] != q - 1):
                    continue
                a = vals[i, s]
                b = ref[i, s]
                sa += a
                sb += b
                saa += a * a
                sbb += b * b
                sab += a * b
                n += 1
            if n < 3:
                out[i, q] = -1.0
                continue
            va = saa - sa * sa / n
            vb = sbb - sb * sb / n
            out[i, q] = (sab - sa * sb / n) / np.sqrt(va * vb) if va > 1e-12 and vb > 1e-12 else -1.0


def _coherent_py(innovation, good, neighbours, floor, out):
    """``out[i]`` False where point ``i``'s innovation lies beyond ``max(floor, 4 MAD)`` of the median
    of its measured neighbours' (``neighbours`` (N, K), -1 padded; kept with fewer than three)."""
    N, K = neighbours.shape
    d = np.empty(K)
    for i in range(N):
        out[i] = True
        if not good[i]:
            continue
        n = 0
        for k in range(K):
            j = neighbours[i, k]
            if j >= 0 and good[j]:
                d[n] = innovation[j]
                n += 1
        if n < 3:
            continue
        med = np.median(d[:n])
        mad = 1.4826 * np.median(np.abs(d[:n] - med))
        out[i] = abs(innovation[i] - med) <= max(floor, 4.0 * mad)


try:
    from numba import njit

    _node = njit(cache=True, nogil=True, inline="always")(_node_py)
    _bilinear = njit(cache=True, nogil=True, inline="always")(_bilinear_py)
    _ncc_sweep = njit(cache=True, nogil=True)(_ncc_sweep_py)
    _sample = njit(cache=True, nogil=True)(_sample_py)
    _ref_scores = njit(cache=True, nogil=True)(_ref_scores_py)
    _coherent = njit(cache=True, nogil=True)(_coherent_py)
except ImportError:  # pragma: no cover - exercised only without numba
    _node, _bilinear = _node_py, _bilinear_py
    _ncc_sweep, _sample, _ref_scores, _coherent = _ncc_sweep_py, _sample_py, _ref_scores_py, _coherent_py


def reference_scores(vals: np.ndarray, ref: np.ndarray, mask: np.ndarray, quarter: np.ndarray) -> np.ndarray:
    """(N, 5): each point's NCC with its reference over the whole patch and over each quarter
    (:func:`_ref_scores_py`)."""
    out = np.empty((vals.shape[0], 5))
    _ref_scores(np.ascontiguousarray(vals, float), np.ascontiguousarray(ref, float), np.ascontiguousarray(mask),
                np.ascontiguousarray(quarter, np.int64), out)
    return out


def coherent(innovation: np.ndarray, good: np.ndarray, neighbours: np.ndarray, floor: float) -> np.ndarray:
    """Which of the ``good`` points' innovations agree with their measured neighbours'
    (:func:`_coherent_py`)."""
    out = np.ones(innovation.shape[0], np.bool_)
    _coherent(np.ascontiguousarray(np.nan_to_num(innovation), float), np.ascontiguousarray(good, np.bool_),
              np.ascontiguousarray(neighbours, np.int64), float(floor), out)
    return out

#: Points from which a sweep is split over two threads (the compiled pass releases the GIL; numba's
#: own parallel loops are not used: their default threading layer may not be entered by two threads
#: at once, and the app tracks for several sessions at once).
SPLIT_POINTS = 48
_POOL: list = []


def ncc_sweep(left, right, tab_l, tab_r, u0, du, cand, n_cand, saturated, out_ncc, out_valid) -> None:
    """NCC of the left and right samples of every point at its candidate deflections, in place on
    ``out_ncc`` and ``out_valid`` (:func:`_ncc_sweep_py`), the points split over two threads."""
    N = tab_l.shape[0]
    if N < SPLIT_POINTS:
        _ncc_sweep(left, right, tab_l, tab_r, u0, du, cand, n_cand, saturated, out_ncc, out_valid)
        return
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="ncc-sweep"))
    h = N // 2
    other = _POOL[0].submit(_ncc_sweep, left, right, tab_l[h:], tab_r[h:], u0, du, cand[h:], n_cand[h:], saturated,
                            out_ncc[h:], out_valid[h:])
    _ncc_sweep(left, right, tab_l[:h], tab_r[:h], u0, du, cand[:h], n_cand[:h], saturated, out_ncc[:h],
               out_valid[:h])
    other.result()


def sample_side(proj: "Projector", img, side: int, u, saturated: float):
    """Samples (N, S) of every point's patch in ``img`` (side 0 left, 1 right) at deflections ``u``
    (N,), and their validity (inside the image, not saturated)."""
    out = np.zeros((proj.n_points, proj.n_samples))
    mask = np.zeros((proj.n_points, proj.n_samples), np.bool_)
    _sample(img, proj.tab_l if side == 0 else proj.tab_r, proj.u0, proj.du, np.ascontiguousarray(u, float), out,
            mask, float(saturated))
    return out, mask


def masked_ncc(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Row-wise NCC of ``a`` and ``b`` (N, S) over the samples ``m`` (N, S); NaN where fewer than 3."""
    n = m.sum(axis=1)
    w = m.astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        ma = (a * w).sum(axis=1) / n
        mb = (b * w).sum(axis=1) / n
        da, db = (a - ma[:, None]) * w, (b - mb[:, None]) * w
        r = (da * db).sum(axis=1) / np.sqrt((da * da).sum(axis=1) * (db * db).sum(axis=1))
    return np.where(n >= 3, r, np.nan)


def standardised(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Rows of ``a`` (N, S) standardised over their samples ``m`` (zero elsewhere)."""
    w = m.astype(float)
    n = np.maximum(w.sum(axis=1), 1.0)
    mu = (a * w).sum(axis=1) / n
    d = (a - mu[:, None]) * w
    sd = np.sqrt((d * d).sum(axis=1) / n)
    return d / np.where(sd > 0, sd, 1.0)[:, None]


class Projector:
    """Every sample's pixel, per camera, at deflection nodes: tables (N, S, U, 2) float64."""

    def __init__(self, cal: StereoCalibration, frame: MembraneFrame, xy: np.ndarray, offsets: np.ndarray,
                 max_deflection_mm: float, node_step_mm: float):
        n_nodes = int(np.ceil(max_deflection_mm / node_step_mm)) + 2
        self.u0, self.du = -n_nodes * node_step_mm, float(node_step_mm)
        nodes = self.u0 + self.du * np.arange(2 * n_nodes + 1)
        pts = xy[:, None, :] + offsets[None, :, :]                              # (N, S, 2)
        X = frame.to_world(pts[:, :, None, :].repeat(nodes.size, axis=2), nodes[None, None, :])  # (N, S, U, 3)
        flat = X.reshape(-1, 1, 3)
        pl = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), cal.K1, cal.D1)[0]
        pr = cv2.projectPoints(flat, cv2.Rodrigues(cal.R)[0], cal.T, cal.K2, cal.D2)[0]
        shape = X.shape[:3] + (2,)
        self.tab_l = np.ascontiguousarray(pl.reshape(shape))
        self.tab_r = np.ascontiguousarray(pr.reshape(shape))
        self.n_points, self.n_samples = X.shape[0], X.shape[1]

    def centre(self, u: np.ndarray, centre_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Each point's centre sample in both images (N, 2) at deflections ``u`` (N,)."""
        x = np.clip((np.nan_to_num(u) - self.u0) / self.du, 0, self.tab_l.shape[2] - 1 - 1e-9)
        j = np.floor(x).astype(int)
        w = (x - j)[:, None]
        i = np.arange(self.n_points)
        out = []
        for tab in (self.tab_l, self.tab_r):
            c = tab[i, centre_index]
            out.append((1 - w) * c[i, j] + w * c[i, j + 1])
        return out[0], out[1]
