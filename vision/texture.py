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
from frames spread over the recording (:mod:`vision.texture_map`): each point's patch, found by a
search over the whole deflection range, is kept where its left/right match is strong, and the
point is kept where that happened in enough frames.

Projections are precomputed for every sample of every point at deflection nodes ``node_step_mm``
apart and interpolated linearly between them (the projection of a point moving 1 mm along the
normal is straight to well below a thousandth of a pixel); the correlations run in one compiled
pass (numba).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from formats import MembraneFrame
from formats.calibration import StereoCalibration

from .patches import Projector, coherent, ncc_sweep, patch_offsets, reference_scores, sample_side, standardised
from .prediction import prediction_or_coast
from .tracking import FrameTracks

__all__ = ["TextureParams", "TextureTracker", "SATURATED", "grid_spacing", "prepared", "search"]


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
    smooth_sigma_px, fine_sigma_px : float
        The images are correlated after a difference of Gaussians of these sigmas (0: the image
        itself): shading and the lobe of a broad highlight, smooth and seen at other surface points
        by each camera, would pull a low-contrast texture's match. ``smooth_sigma_px`` None: chosen
        per recording at the initialisation (:data:`SMOOTH_CHOICES`), the one under which the
        points' patches agree with their own median texture in more frames.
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
    innovation_weight, unseen_spread_mm : float
        The search range is ``search_sigmas`` times the prediction's standard deviation combined with
        the point's recent innovations (an exponential mean of their squares with this weight;
        ``unseen_spread_mm`` before the point's first measurement): an estimator still converging is
        overconfident, and its misses show in the innovations.
    adopt_ncc : float
        A point without a reference texture is measured only where its left/right NCC reaches this and
        the deflection agrees with the prediction (within three of its spreads); that patch then
        becomes its reference.
    coherence_mm, coherence_radius : float
        A measurement's innovation must lie within ``max(coherence_mm, 4 MAD)`` of its neighbours'
        (those within ``coherence_radius`` grid spacings; :meth:`TextureTracker._coherent`).
    min_agree_ncc : float
        An initialisation frame's patch enters a point's reference where its NCC with the median over
        the frames reaches this.
    init_coherence_mm : float
        In the initialisation frames (no prediction yet), a match must lie within this of the median
        deflection of its matched neighbours (1.2 grid spacings).
    hidden_ncc : float
        A point whose patch at the prediction correlates less than this with its reference texture in
        either image is taken as hidden and not searched (the instrument lies over it).
    research_per_frame : int
        Points whose best match lay at the edge of the range the prediction bounds (the prediction
        is off, not the point hidden) searched again over three times that range (at least 3 mm),
        at most this many a frame (those measured longest ago first).
    """

    patch_half_px: int = 6
    min_ncc: float = 0.8
    min_ref_ncc: float = 0.7
    saturated: float = 250.0
    max_masked: float = 0.25
    smooth_sigma_px: float | None = None
    fine_sigma_px: float = 0.0
    search_sigmas: float = 4.0
    min_search_mm: float = 0.75
    max_deflection_mm: float = 15.0
    coarse_step_mm: float = 1.0
    node_step_mm: float = 1.0
    spacing_mm: float | None = None
    max_radius: float = 0.85
    min_frames: int = 2
    coast_growth_mm_per_s: float = 20.0
    research_per_frame: int = 16
    hidden_ncc: float = 0.3
    innovation_weight: float = 0.2
    adopt_ncc: float = 0.9
    coherence_mm: float = 1.0
    init_coherence_mm: float = 3.0
    min_agree_ncc: float = 0.5
    coherence_radius: float = 2.0
    unseen_spread_mm: float = 1.0


def grid_spacing(frame: MembraneFrame, params: TextureParams) -> float:
    """The texture points' grid spacing, mm."""
    return params.spacing_mm if params.spacing_mm is not None else frame.radius_mm / 7.0


#: What the prepared images hold where the raw image was saturated (the compiled pass leaves it out).
SATURATED = 1e9


def prepared(img: np.ndarray, params: TextureParams) -> np.ndarray:
    """The image the correlations read: float32, its smooth part (shading, a broad highlight's
    lobe: seen at other surface points by each camera) taken away by a difference of Gaussians,
    and :data:`SATURATED` where the raw image reaches ``params.saturated`` or lies next to
    such a pixel (a glint and its halo)."""
    g = img.astype(np.float32)
    fine = cv2.GaussianBlur(g, (0, 0), params.fine_sigma_px) if params.fine_sigma_px > 0 else g
    sigma = params.smooth_sigma_px or 0.0
    out = fine - cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else fine
    hot = (img >= params.saturated).astype(np.uint8)
    if hot.any():
        hot = cv2.dilate(hot, np.ones((3, 3), np.uint8))
        out[hot > 0] = SATURATED
    return out


def _parabola(y0, y1, y2):
    """Offset (in steps, within +-1) and height of the vertex of the parabola through three equally
    spaced values; 0 and the middle value where they do not bend down."""
    den = y0 - 2 * y1 + y2
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.where(den < 0, 0.5 * (y0 - y2) / den, 0.0)
    delta = np.clip(np.nan_to_num(delta), -1.0, 1.0)
    return delta, np.where(den < 0, y1 - 0.25 * (y0 - y2) * delta, y1)


def search(proj: Projector, left, right, centre: np.ndarray, half_range: np.ndarray, params: TextureParams,
           active: np.ndarray | None = None):
    """Coarse then fine NCC search per point. Returns ``(u (N,), ncc (N,), valid (N,), at_edge (N,))``;
    ``u`` is NaN where no candidate correlated, and for the points not ``active`` (not searched).

    The coarse grid spans the range in steps of at most ``coarse_step_mm`` (seven candidates up to a
    range of three of those steps); a parabola through the best and its neighbours, then three candidates a
    quarter step apart around its vertex and a parabola through them (the NCC's peak along the
    normal is a few mm wide: the disparity changes by about half a pixel per mm at 300 mm)."""
    N = proj.n_points
    rows = np.arange(N)
    step = np.minimum(params.coarse_step_mm, half_range / 3.0)
    k = np.ceil(half_range / step - 1e-9).astype(int)
    n_c = (2 * k + 1).astype(np.int64)
    if active is not None:
        n_c[~active] = 0
    C = max(int(n_c.max()), 1) if N else 1
    cand = centre[:, None] + (np.arange(C)[None, :] - k[:, None]) * step[:, None]
    ncc = np.full((N, C), -2.0)
    valid = np.zeros((N, C))
    ncc_sweep(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, cand, n_c, SATURATED, ncc, valid)
    ncc = np.where(np.arange(C)[None, :] < n_c[:, None], ncc, -2.0)
    best = ncc.argmax(axis=1)
    at_edge = (best == 0) | (best == n_c - 1)
    j = np.clip(best, 1, np.maximum(n_c - 2, 1))
    delta, _ = _parabola(ncc[rows, j - 1], ncc[rows, j], ncc[rows, np.minimum(j + 1, C - 1)])
    u1 = cand[rows, j] + delta * step
    fine = step / 4.0
    fc = u1[:, None] + np.arange(-1, 2)[None, :] * fine[:, None]
    fn = np.full((N, 3), -2.0)
    fv = np.zeros((N, 3))
    ncc_sweep(left, right, proj.tab_l, proj.tab_r, proj.u0, proj.du, fc,
              np.full(N, 3, np.int64) if active is None else np.where(active, 3, 0).astype(np.int64), SATURATED, fn, fv)
    delta, peak = _parabola(fn[:, 0], fn[:, 1], fn[:, 2])
    u = u1 + delta * fine
    ok = (fn > -2).all(axis=1)
    return np.where(ok, u, np.nan), np.where(ok, peak, -2.0), fv[:, 1], at_edge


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
    texture : vision.texture_map.TextureMap
    params : TextureParams
    extra_xy : ndarray of shape (P, 2), optional
        Points measured first (their reference textures are taken from the frames given to
        ``extra_frames``, like the map's; without those, only the left/right match is checked).
    """

    def __init__(self, cal: StereoCalibration, frame: MembraneFrame, texture,
                 params: TextureParams = TextureParams(), *, extra_xy=None, extra_reference=None):
        self.cal, self.frame, self.texture, self.params = cal, frame, texture, params
        extra = np.zeros((0, 2)) if extra_xy is None else np.asarray(extra_xy, float).reshape(-1, 2)
        self.n_extra = extra.shape[0]
        self.xy_mm = np.vstack([extra, texture.xy_mm])
        offsets = patch_offsets(cal, frame, params.patch_half_px)
        self._centre = int(np.argmin(np.hypot(offsets[:, 0], offsets[:, 1])))
        self._quarter = ((offsets[:, 0] >= 0).astype(np.int64) + 2 * (offsets[:, 1] >= 0))   # each sample's
        self._proj = Projector(cal, frame, self.xy_mm, offsets, params.max_deflection_mm, params.node_step_mm)
        S = offsets.shape[0]
        ref = np.full((self.xy_mm.shape[0], S), np.nan)
        if extra_reference is not None:
            ref[:self.n_extra] = extra_reference
        ref[self.n_extra:] = texture.reference
        self.reference = ref
        n = self.xy_mm.shape[0]
        spacing = grid_spacing(frame, params)
        d = np.hypot(*(self.xy_mm[:, None, :] - self.xy_mm[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        lists = [np.flatnonzero(row <= params.coherence_radius * spacing) for row in d]
        self._neighbours = np.full((n, max([len(x) for x in lists] + [1])), -1)
        for i, x in enumerate(lists):
            self._neighbours[i, :len(x)] = x
        self._last_u = np.full(n, np.nan)
        self._last_t = np.full(n, -np.inf)
        self._innovation_ms = np.full(n, np.nan)      # each point's recent squared innovation, mm^2

    def __len__(self) -> int:
        return self.xy_mm.shape[0]

    def _coherent(self, innovation: np.ndarray, good: np.ndarray) -> np.ndarray:
        """Which measurements agree with their neighbours' (the surface is smooth, so a prediction's
        error is too): each innovation within ``max(coherence_mm, 4 MAD)`` of the median of the
        measured points' innovations within ``coherence_radius`` grid spacings (kept where fewer
        than three neighbours were measured; :func:`vision.patches.coherent`). What the instrument
        shows, centimetres above the membrane, falls out here when its own look-alike passed the other
        checks."""
        return coherent(innovation, good, self._neighbours, self.params.coherence_mm)

    def _prediction(self, t, predicted_u, predicted_std):
        return prediction_or_coast(t, predicted_u, predicted_std, self._last_u, self._last_t, 0.1,
                                   self.params.coast_growth_mm_per_s)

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
        # the range the prediction bounds, widened by how far off the predictions have been here
        # (an estimator that has not converged is overconfident): the point's recent innovations
        ms = np.where(np.isfinite(self._innovation_ms), self._innovation_ms, p.unseen_spread_mm ** 2)
        spread = np.sqrt(std ** 2 + (ms if predicted_u is not None else 0.0))
        half = np.clip(np.where(np.isfinite(spread), p.search_sigmas * spread, np.inf), p.min_search_mm,
                       p.max_deflection_mm)
        centre = np.where(np.isfinite(std), np.clip(u0, -p.max_deflection_mm, p.max_deflection_mm), 0.0)
        L, R = prepared(left, p), prepared(right, p)
        has_ref = np.isfinite(self.reference).all(axis=1)
        ref = np.nan_to_num(self.reference)
        # a patch that looks nothing like its texture at the prediction is hidden (the instrument is over
        # it): not searched
        hidden = np.zeros(n, bool)
        for side, img in enumerate((L, R)):
            vals, m = sample_side(self._proj, img, side, centre, SATURATED)
            hidden |= has_ref & (reference_scores(vals, ref, m, self._quarter)[:, 0] < p.hidden_ncc)
        u, ncc, valid, edge = search(self._proj, L, R, centre, half, p, active=~hidden)
        again = np.flatnonzero(edge & ~hidden & (half < p.max_deflection_mm))
        if again.size and p.research_per_frame > 0:      # the prediction is off: three times the range, for a few
            again = again[np.argsort(self._last_t[again], kind="stable")[:p.research_per_frame]]
            wide = half.copy()
            wide[again] = np.minimum(np.maximum(3.0 * half[again], 3.0), p.max_deflection_mm)
            sel = np.zeros(n, bool)
            sel[again] = True
            u2, n2, v2, e2 = search(self._proj, L, R, centre, wide, p, active=sel)
            u[again], ncc[again], valid[again], edge[again] = u2[again], n2[again], v2[again], e2[again]
        matched = np.isfinite(u) & (ncc >= p.min_ncc) & (valid >= 1 - p.max_masked)
        ok = matched & ~edge
        # each image's samples at the match must look like the point's reference texture
        uu = np.where(np.isfinite(u), u, 0.0)
        score = np.full(n, np.inf)
        samples = [sample_side(self._proj, img, side, uu, SATURATED) for side, img in enumerate((L, R))]
        for vals, m in samples:                  # each quarter of the patch: an edge cutting one shows there
            score = np.minimum(score, reference_scores(vals, ref, m, self._quarter)[:, 1:].min(axis=1))
        # a point without a reference yet (hidden in every initialisation frame) is measured only where
        # the match is strong and agrees with the prediction; that match then becomes its reference
        fresh = ~has_ref & ok & (ncc >= p.adopt_ncc) & (np.abs(u - u0) <= 3 * spread)
        score = np.where(has_ref, score, np.where(fresh, np.inf, -np.inf))
        good = ok & (score >= p.min_ref_ncc)
        if fresh.any():
            (vals, m), (vals_r, m_r) = samples
            both = m & m_r
            adopt = np.flatnonzero(fresh & (both.mean(axis=1) >= 1 - p.max_masked))
            ref = 0.5 * (standardised(vals, both) + standardised(vals_r, both))
            self.reference[adopt] = standardised(ref, both)[adopt]
        if predicted_u is not None:
            good &= self._coherent(u - u0, good)
        position = np.full((n, 3), np.nan)
        position[good] = self.frame.to_world(self.xy_mm[good], u[good])
        pl, pr = self._proj.centre(np.where(good, u, centre), self._centre)
        uv_l = np.where(good[:, None], pl, np.nan)
        uv_r = np.where(good[:, None], pr, np.nan)
        ppl, ppr = self._proj.centre(centre, self._centre)
        source = good.astype(np.int8)
        if predicted_u is not None:
            inn2 = (u[good] - u0[good]) ** 2
            prev = self._innovation_ms[good]
            self._innovation_ms[good] = np.where(np.isfinite(prev), (1 - p.innovation_weight) * prev
                                                 + p.innovation_weight * inn2, inn2)
        self._last_u[good] = u[good]
        self._last_t[good] = t
        return FrameTracks(position, uv_l, uv_r, ppl, ppr, np.zeros(n, int), source, matched & ~good)
