"""Markerless tracking: a surface measured by its own texture, at fixed membrane coordinates.

In this model a point ``(x, y)`` of the membrane moves only along the normal, so the unknown at a
point is one number, its deflection ``u``. A patch of the surface around ``(x, y)`` (a grid of
points on the membrane, about one pixel apart in the images) is projected into both images at a
candidate ``u``; where ``u`` is right the two images show the same texture there, and their
normalised cross-correlation (NCC) peaks. That is a plane sweep along the normal, one point at a
time (Collins' space-sweep, with the membrane's own geometry):

1. The estimator's predicted deflection and its standard deviation bound the search
   (``prior ± max(search_sigmas σ, min_search_mm)``; without a prediction ``± max_deflection_mm``).
2. The NCC of the left and right samples is evaluated on a coarse grid of ``u`` over that range,
   then on a fine grid around its best, and the peak refined by a parabola (sub-pixel).
3. **Never a wrong point.** A sample that is saturated in either image (a wet highlight) is left
   out of the correlation, and a patch with more than ``max_masked`` left out gives no measurement,
   so a highlight cannot pull a match. A peak below ``min_ncc`` (a weak match), at the edge of its
   search range, or whose samples do not look like the point's reference texture (``min_ref_ncc``:
   the instrument, or its shadow, cutting the patch in either image) gives none either.

The reference texture of each point, and which points carry texture enough to be followed, come
from frames spread over the recording (:func:`build_texture_map`): each point's patch, found by a
search over the whole deflection range, is kept where its left/right match is strong, and the
point is kept where that happened in enough frames.

Projections are precomputed for every sample of every point at deflection nodes ``node_step_mm``
apart and interpolated linearly between them (the projection of a point moving 1 mm along the
normal is straight to well below a thousandth of a pixel); the correlations run in one compiled
pass (numba).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formats import MembraneFrame
from formats.calibration import StereoCalibration

from .patches import Projector, masked_ncc, ncc_sweep, patch_offsets, sample_side, standardised
from .tracking import FrameTracks

__all__ = ["TextureParams", "TextureMap", "TextureTracker", "TextureTooWeak", "texture_grid", "build_texture_map",
           "initialise_texture", "reference_textures"]


class TextureTooWeak(ValueError):
    """The membrane carries too little texture to be followed (says where, and how much was)."""


@dataclass(frozen=True)
class TextureParams:
    """Texture tracking settings (units mm and gray levels).

    Attributes
    ----------
    patch_half_px : int
        Half-size of a point's patch, in samples about one pixel apart (so ``2 h + 1`` squared samples).
    min_ncc : float
        Least left/right NCC of a measurement.
    min_ref_ncc : float
        Least NCC of each image's samples with the point's reference texture.
    saturated : float
        Gray level from which a sample counts as a highlight and is left out (8-bit images).
    max_masked : float
        Largest fraction of a patch's samples left out (highlights, outside the image).
    search_sigmas, min_search_mm, max_deflection_mm : float
        The search range around the prediction: ``max(search_sigmas std, min_search_mm)``, at most
        ``max_deflection_mm`` (the whole range where no prediction exists).
    coarse_step_mm : float
        Largest step of the coarse search grid.
    node_step_mm : float
        Deflection nodes of the projection tables.
    spacing_mm : float or None
        Spacing of the texture points' grid (None: a seventh of the radius).
    max_radius : float
        Texture points lie within this fraction of the radius (the rim's wall and the plate's edge
        are not membrane).
    min_frames : int
        Least initialisation frames in which a texture point must match for it to be kept.
    coast_growth_mm_per_s : float
        Without an estimator: growth of a point's deflection uncertainty while unmeasured.
    """

    patch_half_px: int = 6
    min_ncc: float = 0.8
    min_ref_ncc: float = 0.7
    saturated: float = 250.0
    max_masked: float = 0.25
    search_sigmas: float = 4.0
    min_search_mm: float = 0.75
    max_deflection_mm: float = 15.0
    coarse_step_mm: float = 0.5
    node_step_mm: float = 1.0
    spacing_mm: float | None = None
    max_radius: float = 0.85
    min_frames: int = 2
    coast_growth_mm_per_s: float = 20.0


def texture_grid(frame: MembraneFrame, params: TextureParams = TextureParams()) -> np.ndarray:
    """Candidate texture points (T, 2): a hexagonal grid within ``max_radius`` of the radius."""
    a = frame.radius_mm
    s = params.spacing_mm if params.spacing_mm is not None else a / 7.0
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


def _gray_f32(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img, dtype=np.float32)


def _search(proj: Projector, left, right, centre: np.ndarray, half_range: np.ndarray, params: TextureParams):
    """Coarse then fine NCC search per point. Returns ``(u (N,), ncc (N,), valid (N,), at_edge (N,))``;
    ``u`` is NaN where no candidate correlated."""
    N = proj.n_points
    step = np.minimum(params.coarse_step_mm, half_range / 3.0)
    k = np.ceil(half_range / step).astype(int)
    n_c = (2 * k + 1).astype(np.int64)
    C = int(n_c.max()) if N else 1
    offs = np.arange(C)[None, :] - k[:, None]
    cand = centre[:, None] + offs * step[:, None]
    ncc = np.full((N, C), -2.0)
    valid = np.zeros((N, C))
    ncc_sweep(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, cand, n_c, float(params.saturated), ncc, valid)
    col = np.arange(C)[None, :]
    ncc = np.where(col < n_c[:, None], ncc, -2.0)
    best = ncc.argmax(axis=1)
    rows = np.arange(N)
    at_edge = (best == 0) | (best == n_c - 1)
    u_best = cand[rows, best]
    # fine: five candidates a quarter of the coarse step apart around the best, then a parabola
    fine_step = step / 4.0
    fc = u_best[:, None] + np.arange(-2, 3)[None, :] * fine_step[:, None]
    fn = np.full((N, 5), -2.0)
    fv = np.zeros((N, 5))
    ncc_sweep(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, fc, np.full(N, 5, np.int64),
               float(params.saturated), fn, fv)
    j = np.clip(fn.argmax(axis=1), 1, 3)
    y0, y1, y2 = fn[rows, j - 1], fn[rows, j], fn[rows, j + 1]
    den = y0 - 2 * y1 + y2
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.where(den < 0, 0.5 * (y0 - y2) / den, 0.0)
    delta = np.clip(np.nan_to_num(delta), -1.0, 1.0)
    u = fc[rows, j] + delta * fine_step
    peak = np.where(den < 0, y1 - 0.25 * (y0 - y2) * delta, y1)
    ok = fn[rows, j] > -2
    return np.where(ok, u, np.nan), np.where(ok, peak, -2.0), fv[rows, j], at_edge


def _accumulate(proj: Projector, frames, params: TextureParams):
    """Each point searched over the whole deflection range in each frame; the standardised samples
    of both images summed where the match is good. Returns ``(sum (N, S), count (N, S), frames
    matched (N,), best NCC (N,), frames)``."""
    N, S = proj.n_points, proj.n_samples
    acc = np.zeros((N, S))
    cnt = np.zeros((N, S))
    seen = np.zeros(N, int)
    best_ncc = np.full(N, -2.0)
    n_frames = 0
    for left, right in frames:
        n_frames += 1
        L, R = _gray_f32(left), _gray_f32(right)
        u, ncc, valid, edge = _search(proj, L, R, np.zeros(N), np.full(N, params.max_deflection_mm), params)
        good = np.isfinite(u) & (ncc >= params.min_ncc) & (valid >= 1 - params.max_masked) & ~edge
        best_ncc = np.maximum(best_ncc, np.where(np.isfinite(ncc), ncc, -2.0))
        if not good.any():
            continue
        uu = np.where(good, u, 0.0)
        for side, img in enumerate((L, R)):
            vals, m = sample_side(proj, img, side, uu, params.saturated)
            m &= good[:, None]
            acc += standardised(vals, m) * m
            cnt += m
        seen += good
    return acc, cnt, seen, best_ncc, n_frames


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
    acc, cnt, seen, best_ncc, n_frames = _accumulate(proj, frames, params)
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


class TextureTracker:
    """Measures the deflection at fixed membrane points by their texture, frame by frame.

    The points are the texture map's (measured, fed to the filter) after any others given in
    ``extra_xy`` (points of interest: measured too, so that what the tracker saw there can be
    shown and scored, but never fed to the filter). :meth:`track` returns a
    :class:`vision.tracking.FrameTracks` in that order, like the marker tracker's.

    Parameters
    ----------
    cal : StereoCalibration
    frame : MembraneFrame
    texture : TextureMap
    params : TextureParams
    extra_xy : ndarray of shape (P, 2), optional
        Points measured first (their reference textures are taken from the frames given to
        ``extra_frames``, like the map's; without those, only the left/right match is checked).
    """

    def __init__(self, cal: StereoCalibration, frame: MembraneFrame, texture: TextureMap,
                 params: TextureParams = TextureParams(), *, extra_xy=None, extra_reference=None):
        self.cal, self.frame, self.texture, self.params = cal, frame, texture, params
        extra = np.zeros((0, 2)) if extra_xy is None else np.asarray(extra_xy, float).reshape(-1, 2)
        self.n_extra = extra.shape[0]
        self.xy_mm = np.vstack([extra, texture.xy_mm])
        offsets = patch_offsets(cal, frame, params.patch_half_px)
        self._centre = int(np.argmin(np.hypot(offsets[:, 0], offsets[:, 1])))
        self._quadrants = [((offsets[:, 0] >= 0) == sx) & ((offsets[:, 1] >= 0) == sy)
                           for sx in (False, True) for sy in (False, True)]
        self._proj = Projector(cal, frame, self.xy_mm, offsets, params.max_deflection_mm, params.node_step_mm)
        S = offsets.shape[0]
        ref = np.full((self.xy_mm.shape[0], S), np.nan)
        if extra_reference is not None:
            ref[:self.n_extra] = extra_reference
        ref[self.n_extra:] = texture.reference
        self.reference = ref
        n = self.xy_mm.shape[0]
        self._last_u = np.full(n, np.nan)
        self._last_t = np.full(n, -np.inf)

    def __len__(self) -> int:
        return self.xy_mm.shape[0]

    def _prediction(self, t, predicted_u, predicted_std):
        p = self.params
        if predicted_u is None:
            known = np.isfinite(self._last_u)
            u = np.where(known, self._last_u, 0.0)
            std = np.where(known, 0.1 + p.coast_growth_mm_per_s * (t - self._last_t), np.inf)
            return u, std
        u = np.asarray(predicted_u, float)
        std = np.asarray(predicted_std, float)
        bad = ~np.isfinite(u) | ~np.isfinite(std)
        return np.where(bad, 0.0, u), np.where(bad, np.inf, std)

    def track(self, left: np.ndarray, right: np.ndarray, t: float, predicted_u=None, predicted_std=None):
        """Measure every point in one stereo frame.

        Parameters
        ----------
        left, right : ndarray of uint8 (H, W)
        t : float
            Frame time, s (for the coasting prediction without an estimator).
        predicted_u, predicted_std : ndarray of shape (n_points,), optional
            The estimator's predicted deflection and its standard deviation, mm.
        """
        p = self.params
        n = len(self)
        u0, std = self._prediction(t, predicted_u, predicted_std)
        half = np.clip(np.where(np.isfinite(std), p.search_sigmas * std, np.inf), p.min_search_mm,
                       p.max_deflection_mm)
        centre = np.where(np.isfinite(std), np.clip(u0, -p.max_deflection_mm, p.max_deflection_mm), 0.0)
        L, R = _gray_f32(left), _gray_f32(right)
        u, ncc, valid, edge = _search(self._proj, L, R, centre, half, p)
        matched = np.isfinite(u) & (ncc >= p.min_ncc) & (valid >= 1 - p.max_masked)
        ok = matched & ~edge
        # each image's samples at the match must look like the point's reference texture
        uu = np.where(np.isfinite(u), u, 0.0)
        has_ref = np.isfinite(self.reference).all(axis=1)
        ref = np.nan_to_num(self.reference)
        score = np.full(n, np.inf)
        for side, img in enumerate((L, R)):
            vals, m = sample_side(self._proj, img, side, uu, p.saturated)
            for q in self._quadrants:      # each quarter of the patch: an edge cutting one shows there
                score = np.minimum(score, np.nan_to_num(masked_ncc(vals, ref, m & q), nan=-1.0))
        score = np.where(has_ref, score, np.inf)
        good = ok & (score >= p.min_ref_ncc)
        self.last_ref_score = score
        position = np.full((n, 3), np.nan)
        position[good] = self.frame.to_world(self.xy_mm[good], u[good])
        pl, pr = self._proj.centre(np.where(good, u, centre), self._centre)
        uv_l = np.where(good[:, None], pl, np.nan)
        uv_r = np.where(good[:, None], pr, np.nan)
        ppl, ppr = self._proj.centre(centre, self._centre)
        source = good.astype(np.int8)
        self._last_u[good] = u[good]
        self._last_t[good] = t
        self.last_ncc = ncc
        return FrameTracks(position, uv_l, uv_r, ppl, ppr, np.zeros(n, int), source, matched & ~good)


def initialise_texture(rec, cal: StereoCalibration, frame: MembraneFrame, *, params: TextureParams | None = None,
                       n_frames: int = 12, points_xy=None):
    """The texture map of a recording and, for the points of interest ``points_xy`` (P, 2), their
    reference textures, from ``n_frames`` frames spread evenly over it. Returns ``(texture_map,
    params, poi_reference (P, S) or None)``."""
    params = TextureParams() if params is None else params
    ks = np.unique(np.linspace(0, rec.n_frames - 1, min(n_frames, rec.n_frames)).astype(int))
    frames = [rec.gray(int(k)) for k in ks]
    texture = build_texture_map(cal, frame, frames, params)
    poi_ref = None
    if points_xy is not None and len(points_xy):
        poi_ref = reference_textures(cal, frame, frames, np.asarray(points_xy, float).reshape(-1, 2), params)
    return texture, params, poi_ref


def reference_textures(cal: StereoCalibration, frame: MembraneFrame, frames, xy: np.ndarray,
                       params: TextureParams = TextureParams()) -> np.ndarray:
    """Reference textures (P, S) of the points ``xy``, from the frames where each matched (NaN rows
    where a point never matched: it is then checked by its left/right match alone)."""
    offsets = patch_offsets(cal, frame, params.patch_half_px)
    proj = Projector(cal, frame, xy, offsets, params.max_deflection_mm, params.node_step_mm)
    acc, cnt, seen, _, _ = _accumulate(proj, frames, params)
    ref = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    ref = standardised(ref, cnt > 0)
    ref[seen == 0] = np.nan
    return ref
