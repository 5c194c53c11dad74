"""Calibrated intervals by online conformal calibration: adaptive conformal inference (ACI,
Gibbs and Candès, NeurIPS 2021), causal and free of a Gaussian assumption.

For each horizon, each level ``L`` (68 % and 95 %) and each group of markers (the held-out markers,
the measurement markers), a run keeps a miscoverage ``alpha_t`` (starting at ``1 - L``) and the
scores of its recent predictions: ``|measured - predicted|`` of every frame a marker was measured
at, the measured value standing in for the truth (it carries the vision's error, so the intervals
are, if anything, wide by that). The half-width issued at frame ``j`` (for the predictions made
there) is the ``1 - alpha_j`` quantile of the scores known at ``j`` over the last ``window_s``
(sorted once per block of ``BLOCK`` frames, from the scores before the block; one sort serves
both levels); when the scores of
a frame arrive, each is checked against the half-width that was issued for it and ``alpha``
moves by ``gamma (1 - L - err)``: too many misses narrow ``alpha`` and widen the interval, and the
long-run miscoverage is ``1 - L`` to within ``(1 + gamma) / (gamma T)`` whatever the errors' law
(their Proposition 4.1). Points never measured (points of interest) take the held-out group's::

    q = conformal_halfwidths(t, measured, predicted, source, groups=[held_out, measurement])
    q[0.68]        # (F, M) half-widths at 68 %, NaN before enough scores
"""

from __future__ import annotations

import numpy as np

from estimator.filter.kernel import HAVE_NUMBA
from estimator.run.horizon import lead_source_frames

if HAVE_NUMBA:
    from numba import njit

__all__ = ["LEVELS", "GAMMA", "WINDOW_S", "MIN_SCORES", "BLOCK", "BIAS_S", "conformal_halfwidths", "aci_halfwidths",
           "run_intervals", "persistent_offset"]

#: The levels of the intervals the results report (the spec's ``*_q68_mm``, ``*_q95_mm``).
LEVELS = (0.68, 0.95)
#: ACI's step (Gibbs and Candès's choice, 0.005).
GAMMA = 0.005
#: The past whose scores the quantile is taken over, s.
WINDOW_S = 5.0
#: Fewer scores than this in the window: no interval yet (NaN).
MIN_SCORES = 50
#: The past over which a marker's persistent offset between its measured value and the posterior
#: (the vision's bias at that marker: a triangulation offset, a texture patch off its point) is
#: taken, s: two cardiac periods at 1 Hz.
BIAS_S = 2.0
#: The window's scores are sorted once per block of this many frames (0.22 s at 72 fps).
BLOCK = 16


def aci_halfwidths(scores: np.ndarray, source: np.ndarray, level, window: int, *, gamma: float = GAMMA,
                   min_scores: int = MIN_SCORES, block: int = BLOCK) -> np.ndarray:
    """The half-width issued at each frame by ACI at ``level`` (a float: (F,); a sequence of
    levels: (L, F), one calibrator each over the same sorted window) over ``scores`` (F, C): the
    scores arriving at frame k (NaN where none) of the predictions made at ``source[k]`` (-1:
    none), the quantile over the last ``window`` frames (see the module docstring)."""
    scores = np.ascontiguousarray(scores, dtype=np.float64).reshape(np.shape(scores)[0], -1)
    source = np.ascontiguousarray(source, dtype=np.int64)
    if source.shape != (scores.shape[0],):
        raise ValueError(f"source has shape {source.shape}, expected ({scores.shape[0]},)")
    levels = np.atleast_1d(np.asarray(level, dtype=np.float64))
    if not np.all((levels > 0.0) & (levels < 1.0)):
        raise ValueError(f"levels must be in (0, 1), got {level!r}")
    out = np.full((levels.size, scores.shape[0]), np.nan)
    _aci(scores, source, 1.0 - levels, float(gamma), int(max(window, 1)), int(min_scores), int(max(block, 1)), out)
    return out[0] if np.ndim(level) == 0 else out


def _aci(scores, source, alpha_target, gamma, window, min_scores, block, out):
    F, C = scores.shape
    L = alpha_target.size
    a = alpha_target.copy()
    buf = np.empty(window * C)
    srt = np.empty(0)
    for i in range(F):
        j = source[i]
        for lv in range(L):
            if 0 <= j <= i and np.isfinite(out[lv, j]):      # the scores of frame i against what was issued
                n = 0
                e = 0
                for c in range(C):
                    s = scores[i, c]
                    if np.isfinite(s):
                        n += 1
                        if s > out[lv, j]:
                            e += 1
                if n > 0:
                    a[lv] += gamma * (alpha_target[lv] - e / n)
        if i % block == 0:                                   # the window's scores known before frame i
            m = 0
            for r in range(max(0, i - window), i):
                for c in range(C):
                    s = scores[r, c]
                    if np.isfinite(s):
                        buf[m] = s
                        m += 1
            srt = np.sort(buf[:m])
        m = srt.size
        if m < min_scores:
            continue
        for lv in range(L):
            if a[lv] <= 0.0:
                out[lv, i] = srt[m - 1]                      # (ACI's infinite interval: the largest score)
            elif a[lv] >= 1.0:
                out[lv, i] = 0.0
            else:
                pos = (1.0 - a[lv]) * (m - 1)                # numpy's linear quantile
                lo = int(np.floor(pos))
                hi = min(lo + 1, m - 1)
                out[lv, i] = srt[lo] + (pos - lo) * (srt[hi] - srt[lo])


if HAVE_NUMBA:
    _aci = njit(cache=True, nogil=True)(_aci)


def conformal_halfwidths(t: np.ndarray, measured: np.ndarray, predicted: np.ndarray, source: np.ndarray, groups, *,
                         levels=LEVELS, window_s: float = WINDOW_S, distance: np.ndarray | None = None,
                         fallback_group: int = 0) -> dict:
    """The calibrated half-widths (F, M) at each level of the predictions ``predicted`` (F, M) of
    each frame, made at ``source`` (F,) (the horizon rule; -1 where none), scored against
    ``measured`` (F, M; NaN where not measured) — or, with ``distance`` (F, M), against those
    scores given directly (the 3-D distance from a measured position). One calibrator per level and
    marker group (``groups``: index arrays); the markers in no group take ``fallback_group``'s.
    Returns ``{level: (F, M) array}``: the half-width of frame k's prediction is the one issued
    at its source frame (NaN before that had enough scores)."""
    t = np.asarray(t, dtype=np.float64)
    F, M = np.shape(predicted)
    scores_all = np.abs(np.asarray(measured, float) - np.asarray(predicted, float)) if distance is None else \
        np.asarray(distance, float)
    source = np.asarray(source, dtype=np.int64)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    window = int(np.ceil(window_s / max(dt, 1e-9)))
    groups = [np.asarray(g, dtype=np.int64) for g in groups]
    covered = np.zeros(M, bool)
    for g in groups:
        covered[g] = True
    levels = tuple(levels)
    q = np.full((len(levels), F, M), np.nan)
    issued = []
    for g in groups:
        if g.size == 0:
            issued.append(np.full((len(levels), F), np.nan))
            continue
        w = aci_halfwidths(scores_all[:, g], source, levels, window)
        issued.append(w)
        for lv in range(len(levels)):
            q[lv][:, g] = _at_source(w[lv], source)[:, None]
    if (~covered).any() and groups[fallback_group].size:
        for lv in range(len(levels)):
            q[lv][:, ~covered] = _at_source(issued[fallback_group][lv], source)[:, None]
    return {level: q[lv] for lv, level in enumerate(levels)}


def _at_source(issued: np.ndarray, source: np.ndarray) -> np.ndarray:
    """The half-width issued at each frame's source frame (NaN where there is none)."""
    out = np.full(source.size, np.nan)
    ok = source >= 0
    out[ok] = issued[source[ok]]
    return out


def persistent_offset(t: np.ndarray, residual: np.ndarray, window_s: float = BIAS_S) -> np.ndarray:
    """(F, ...) each frame's causal estimate of a persistent offset in ``residual`` (F, ...; the
    measured values minus the posterior, NaN where none): the median of each column over the
    ``window_s`` before the frame's block of ``BLOCK`` frames (NaN where there is none)."""
    r = np.asarray(residual, dtype=np.float64)
    F = r.shape[0]
    dt = float(np.median(np.diff(t))) if F > 1 else 1.0
    W = max(1, int(np.ceil(window_s / max(dt, 1e-9))))
    out = np.full(r.shape, np.nan)
    flat = r.reshape(F, -1)
    o = out.reshape(F, -1)
    for b in range(BLOCK, F, BLOCK):          # once per block, from the frames before it
        seg = flat[max(0, b - W):b]
        ok = np.isfinite(seg).any(axis=0)
        if ok.any():
            o[b:b + BLOCK, ok] = np.nanmedian(seg[:, ok], axis=0)
    return out


def run_intervals(t: np.ndarray, horizons_s, measured: np.ndarray, prior: np.ndarray, ahead: np.ndarray,
                  measurement, *, posterior=None, measured_positions=None, position_prior=None, position_ahead=None,
                  position_posterior=None) -> dict:
    """The spec's calibrated intervals of a run ("Calibrated intervals": ``prior_q68_mm``,
    ``ahead_q95_mm``, ``position_prior_q68_mm``, ...): deflections scored against the measured
    deflections ``measured`` (F, M); the 3-D balls against ``measured_positions`` (F, M, 3) where
    given (else the deflection's scores: the distance along the normal only). Groups: the held-out
    markers that are measured, and the measurement markers; points never measured take the
    held-out markers'.

    With ``posterior`` (F, M) (and ``position_posterior`` (F, M, 3)), each marker's persistent
    offset between its measured values and the posterior (:func:`persistent_offset`, known at the
    frame the prediction is made at) is taken out of its scores: a measured value stands in for the
    truth, and a marker the vision sees a tenth of a millimetre off its point for seconds would
    otherwise widen every interval by that (measured: the coverage at held-out markers of the own
    paper render, one frame ahead, 0.796 / 0.981 without, 0.626 / 0.935 with). What is left of the
    model's own persistent error at a point is taken out with it."""
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, float)
    F, M = measured.shape
    meas = np.zeros(M, bool)
    meas[list(measurement)] = True
    seen = np.isfinite(measured).any(axis=0)
    groups = [np.flatnonzero(~meas & seen), np.flatnonzero(meas)]
    prior_src = np.arange(F) - 1
    srcs = [lead_source_frames(t, h) for h in np.asarray(horizons_s, float).reshape(-1)]
    bias = None if posterior is None else persistent_offset(t, measured - np.asarray(posterior, float))
    out = {}

    def seen_as(src):
        """The measured values less each marker's offset known at the predictions' source frames."""
        if bias is None:
            return measured
        b = bias[np.maximum(src, 0)]
        return measured - np.where(np.isfinite(b) & (src >= 0)[:, None], b, 0.0)

    q = conformal_halfwidths(t, seen_as(prior_src), prior, prior_src, groups)
    for level in LEVELS:
        out[f"prior_q{round(100 * level)}_mm"] = q[level]
    if srcs:
        per = [conformal_halfwidths(t, seen_as(s), ahead[h], s, groups) for h, s in enumerate(srcs)]
        for level in LEVELS:
            out[f"ahead_q{round(100 * level)}_mm"] = np.stack([p[level] for p in per])
    pos = None if measured_positions is None else np.asarray(measured_positions, float)
    bias3 = None if pos is None or position_posterior is None else persistent_offset(
        t, pos - np.asarray(position_posterior, float))

    def dist(pred3, src):
        if pos is None:
            return None
        p = pos
        if bias3 is not None:
            b = bias3[np.maximum(src, 0)]
            p = pos - np.where(np.isfinite(b) & (src >= 0)[:, None, None], b, 0.0)
        return np.linalg.norm(p - pred3, axis=-1)

    if position_prior is not None:
        q = conformal_halfwidths(t, seen_as(prior_src), prior, prior_src, groups,
                                 distance=dist(position_prior, prior_src))
        for level in LEVELS:
            out[f"position_prior_q{round(100 * level)}_mm"] = q[level]
    if position_ahead is not None and srcs:
        per = [conformal_halfwidths(t, seen_as(s), ahead[h], s, groups, distance=dist(position_ahead[h], s))
               for h, s in enumerate(srcs)]
        for level in LEVELS:
            out[f"position_ahead_q{round(100 * level)}_mm"] = np.stack([p[level] for p in per])
    return out
