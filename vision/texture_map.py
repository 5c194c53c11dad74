"""The texture points of a markerless surface: which can be followed, and their reference textures.

From frames spread over the recording (:func:`initialise_texture`), each candidate point (a
hexagonal grid, :func:`texture_grid`) is searched over the whole deflection range in every frame
(:func:`vision.texture.search`). A frame's patch counts for the point where its left/right match is
strong, its deflection agrees with its matched neighbours' (the membrane is smooth, an instrument
above it is not) and its texture agrees with the point's median texture over the frames (what an
instrument passing over the point showed is left out); the point's reference texture is the mean of
those, and the point is kept where that happened in at least ``min_frames`` frames
(:func:`build_texture_map`). A surface with too few such points is refused
(:class:`TextureTooWeak`), saying how much of it was tried and matched.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from formats import MembraneFrame
from formats.calibration import StereoCalibration

from .patches import Projector, masked_ncc, patch_offsets, sample_side, standardised
from .texture import SATURATED, TextureParams, grid_spacing, prepared, search

__all__ = ["TextureTooWeak", "TextureMap", "SMOOTH_CHOICES", "texture_grid", "build_texture_map",
           "initialise_texture", "reference_textures"]


class TextureTooWeak(ValueError):
    """The membrane carries too little texture to be followed (says where, and how much was)."""


def texture_grid(frame: MembraneFrame, params: TextureParams = TextureParams()) -> np.ndarray:
    """Candidate texture points (T, 2): a hexagonal grid within ``max_radius`` of the radius."""
    a = frame.radius_mm
    s = grid_spacing(frame, params)
    r = params.max_radius * a
    ys = np.arange(-np.floor(r / (s * 0.866)), np.floor(r / (s * 0.866)) + 1) * s * 0.866
    pts = []
    for i, y in enumerate(ys):
        xs = np.arange(-np.ceil(r / s) - 1, np.ceil(r / s) + 2) * s + (0.5 * s if i % 2 else 0.0)
        for x in xs:
            if np.hypot(x, y) <= r:
                pts.append((x, y))
    return np.array(pts, float).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class TextureMap:
    """The texture points: membrane coordinates, reference patches, and how often each matched.

    Attributes
    ----------
    xy_mm : ndarray of shape (T, 2)
    reference : ndarray of shape (T, S)
        Each point's reference texture (standardised samples of its patch).
    seen : ndarray of int, shape (T,)
        In how many initialisation frames the point matched.
    candidates : int
        How many grid points were tried (the trackable share is ``T / candidates``).
    """

    xy_mm: np.ndarray
    reference: np.ndarray
    seen: np.ndarray
    candidates: int

    def __len__(self) -> int:
        return self.xy_mm.shape[0]


#: The choices of ``smooth_sigma_px`` when it is None: the image itself, or its detail finer than 4 px.
SMOOTH_CHOICES = (0.0, 4.0)

def _agrees_with_neighbours(u: np.ndarray, good: np.ndarray, neighbours, tol_mm: float) -> np.ndarray:
    """Which deflections lie within ``tol_mm`` of the median of their matched neighbours' (kept where
    fewer than two neighbours matched): the membrane is smooth, an instrument above it is not."""
    out = good.copy()
    for i in np.flatnonzero(good):
        nb = neighbours[i][good[neighbours[i]]]
        if nb.size >= 2 and abs(u[i] - np.median(u[nb])) > tol_mm:
            out[i] = False
    return out


def _neighbour_lists(xy: np.ndarray, radius_mm: float) -> list:
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return [np.flatnonzero(row <= radius_mm) for row in d]


def _accumulate(proj: Projector, frames, params: TextureParams, neighbours=None):
    """Each point searched over the whole deflection range in each frame; its reference texture the
    mean of the standardised samples of both images where the match is good and agrees with the
    others (a median over the frames first, then the frames within ``min_agree_ncc`` of it: what an
    instrument passing over the point showed in a few frames is left out). Returns ``(sum (N, S),
    count (N, S), frames matched (N,), best NCC (N,), frames)``."""
    N, S = proj.n_points, proj.n_samples
    per_frame, masks = [], []
    best_ncc = np.full(N, -2.0)
    n_frames = 0
    for left, right in frames:
        n_frames += 1
        L, R = prepared(left, params), prepared(right, params)
        u, ncc, valid, edge = search(proj, L, R, np.zeros(N), np.full(N, params.max_deflection_mm), params)
        good = np.isfinite(u) & (ncc >= params.min_ncc) & (valid >= 1 - params.max_masked) & ~edge
        if neighbours is not None:
            good &= _agrees_with_neighbours(u, good, neighbours, params.init_coherence_mm)
        best_ncc = np.maximum(best_ncc, np.where(np.isfinite(ncc), ncc, -2.0))
        uu = np.where(good, u, 0.0)
        vals_l, m_l = sample_side(proj, L, 0, uu, SATURATED)
        vals_r, m_r = sample_side(proj, R, 1, uu, SATURATED)
        m = m_l & m_r & good[:, None]
        per_frame.append(0.5 * (standardised(vals_l, m) + standardised(vals_r, m)))
        masks.append(m)
    if not per_frame:
        return np.zeros((N, S)), np.zeros((N, S)), np.zeros(N, int), best_ncc, 0
    z = np.stack(per_frame, axis=1)                     # (N, F, S)
    mk = np.stack(masks, axis=1)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(mk, z, np.nan), axis=1)            # (N, S)
    med = np.nan_to_num(med)
    agree = np.zeros(mk.shape[:2], bool)
    for f in range(z.shape[1]):
        r = masked_ncc(z[:, f], med, mk[:, f])
        agree[:, f] = np.nan_to_num(r, nan=-1.0) >= params.min_agree_ncc
    use = mk & agree[:, :, None]
    acc = (z * use).sum(axis=1)
    cnt = use.sum(axis=1).astype(float)
    return acc, cnt, agree.sum(axis=1), best_ncc, n_frames


def build_texture_map(cal: StereoCalibration, frame: MembraneFrame, frames, params: TextureParams = TextureParams(),
                      *, xy: np.ndarray | None = None) -> TextureMap:
    """The texture points that can be followed, with their reference textures, from initialisation
    frames ``frames`` (pairs of gray images): each candidate point (``xy``, default
    :func:`texture_grid`) searched over the whole deflection range in each frame; kept where its
    left/right match reaches ``min_ncc`` in at least ``min_frames`` frames. Raises
    :class:`TextureTooWeak` (saying where and how much of the membrane could be followed) when fewer
    than 6 points are kept."""
    xy = texture_grid(frame, params) if xy is None else np.asarray(xy, float).reshape(-1, 2)
    offsets = patch_offsets(cal, frame, params.patch_half_px)
    proj = Projector(cal, frame, xy, offsets, params.max_deflection_mm, params.node_step_mm)
    N = proj.n_points
    acc, cnt, seen, best_ncc, n_frames = _accumulate(proj, frames, params,
                                                     _neighbour_lists(xy, 1.2 * grid_spacing(frame, params)))
    keep = seen >= max(1, params.min_frames if n_frames >= params.min_frames else 1)
    if keep.sum() < 6:
        r = np.hypot(xy[:, 0], xy[:, 1])
        raise TextureTooWeak(
            f"the membrane's texture is too weak to follow: {int(keep.sum())} of {N} points within "
            f"{params.max_radius * frame.radius_mm:.1f} mm of the rim's centre matched between the cameras "
            f"(NCC >= {params.min_ncc:g}) in at least {params.min_frames} of {n_frames} frames; the best match "
            f"reached NCC {np.nanmax(best_ncc):.2f}; points out to {r.max():.1f} mm were tried. A markerless "
            "surface needs a visible texture (grain, vessels, speckle) that moves with it")
    ref = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)[keep]
    ref = standardised(ref, cnt[keep] > 0)
    return TextureMap(xy[keep], ref, seen[keep], N)


def initialise_texture(rec, cal: StereoCalibration, frame: MembraneFrame, *, params: TextureParams | None = None,
                       n_frames: int = 12, points_xy=None, log=None):
    """The texture map of a recording and, for the points of interest ``points_xy`` (P, 2), their
    reference textures, from ``n_frames`` frames spread evenly over it. Where ``params.smooth_sigma_px``
    is None, each of :data:`SMOOTH_CHOICES` is tried and the one whose points agree with their median
    texture in more frames on average is kept (said to ``log``). Returns ``(texture_map, params,
    poi_reference (P, S) or None)``."""
    params = TextureParams() if params is None else params
    ks = np.unique(np.linspace(0, rec.n_frames - 1, min(n_frames, rec.n_frames)).astype(int))
    frames = [rec.gray(int(k)) for k in ks]
    if params.smooth_sigma_px is None:
        tried = []
        for sigma in SMOOTH_CHOICES:
            p = replace(params, smooth_sigma_px=sigma)
            try:
                tmap = build_texture_map(cal, frame, frames, p)
            except TextureTooWeak as e:
                tried.append((-1.0, sigma, p, None, e))
                continue
            agree = float(np.sum(tmap.seen)) / tmap.candidates
            tried.append((agree, sigma, p, tmap, None))
        best = max(tried, key=lambda c: (c[0], -c[1]))
        if best[3] is None:
            raise best[4]
        if log is not None:
            log("texture: matched on " + ("the images as they are" if best[1] == 0 else
                                          f"their detail finer than {best[1]:g} px (shading and broad highlights "
                                          "taken away)")
                + " (a point's patch agreed with its texture in " + ", ".join(
                    f"{a:.2f}" for a, *_ in tried) + " frames on average)")
        params, texture = best[2], best[3]
    else:
        texture = build_texture_map(cal, frame, frames, params)
    poi_ref = None
    if points_xy is not None and len(points_xy):
        poi_ref = reference_textures(cal, frame, frames, np.asarray(points_xy, float).reshape(-1, 2), params,
                                     support_xy=texture.xy_mm)
    return texture, params, poi_ref


def reference_textures(cal: StereoCalibration, frame: MembraneFrame, frames, xy: np.ndarray,
                       params: TextureParams = TextureParams(), *, support_xy=None) -> np.ndarray:
    """Reference textures (P, S) of the points ``xy``, from the frames where each matched and agreed
    with its neighbours (among ``xy`` and the texture points ``support_xy``); NaN rows where a point
    never did (it gets its reference from its first strong match that agrees with the prediction)."""
    support = np.zeros((0, 2)) if support_xy is None else np.asarray(support_xy, float).reshape(-1, 2)
    allxy = np.vstack([xy, support])
    offsets = patch_offsets(cal, frame, params.patch_half_px)
    proj = Projector(cal, frame, allxy, offsets, params.max_deflection_mm, params.node_step_mm)
    acc, cnt, seen, _, _ = _accumulate(proj, frames, params, _neighbour_lists(allxy, 1.2 * grid_spacing(frame, params)))
    P = xy.shape[0]
    acc, cnt, seen = acc[:P], cnt[:P], seen[:P]
    ref = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    ref = standardised(ref, cnt > 0)
    ref[seen < max(1, params.min_frames)] = np.nan
    return ref
