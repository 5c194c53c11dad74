"""Per-point predictors the paper compares itself with (Section I), for the evaluation.

Each predicts a point's deflection at frame k from that point's own measurements up to
``t_k - h`` (the rule of the results' ``ahead_mm``, :func:`estimator.lead_source_frames`),
so at a point without measurements (a held-out marker, a point of interest without a
marker) they have nothing:

* :func:`last_value` - zero-order hold of the last measurement;
* :func:`mean_value` - the mean of all past measurements;
* :func:`fourier` - a Fourier series at the excitation's fundamental, fitted by least
  squares to the point's measurements over a sliding window (in the spirit of Thakral et
  al., MICCAI 2001, the paper's reference [4]);
* :func:`autoregressive` - an AR(p) model fitted by least squares to the point's recent
  samples and iterated to the horizon (in the spirit of Nakamura et al., ICRA 2001, [2]).

:func:`baseline_predictions` runs all four with their options.
"""

from __future__ import annotations

import numpy as np

from estimator import SlidingFourierFit, fourier_design, lead_source_frames

__all__ = ["at_horizons", "last_value", "mean_value", "fourier", "autoregressive", "baseline_predictions",
           "BASELINE_NAMES"]

BASELINE_NAMES = ("last value", "mean value", "Fourier series", "autoregressive")


def at_horizons(t: np.ndarray, known: np.ndarray, horizons) -> np.ndarray:
    """(H, F, ...) with frame k of horizon h taken from ``known`` at the last frame j with
    ``t_j <= t_k - h`` (``known[j]`` is what was known at frame j), NaN where none."""
    out = np.full((len(horizons), *known.shape), np.nan)
    for h, lead in enumerate(horizons):
        j = lead_source_frames(t, lead)
        ok = j >= 0
        out[h, ok] = known[j[ok]]
    return out


def _ffill(measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Last finite value at or before each frame, and its frame index (-1 before any)."""
    F, n = measured.shape
    idx = np.where(np.isfinite(measured), np.arange(F)[:, None], -1)
    idx = np.maximum.accumulate(idx, axis=0)
    vals = np.where(idx >= 0, measured[np.maximum(idx, 0), np.arange(n)[None, :]], np.nan)
    return vals, idx


def last_value(t, measured, horizons) -> np.ndarray:
    """(H, F, n_markers) zero-order-hold predictions."""
    return at_horizons(t, _ffill(measured)[0], horizons)


def mean_value(t, measured, horizons) -> np.ndarray:
    """(H, F, n_markers) predictions by the running mean of all past measurements."""
    finite = np.isfinite(measured)
    csum = np.cumsum(np.where(finite, measured, 0.0), axis=0)
    cnt = np.cumsum(finite, axis=0)
    return at_horizons(t, np.where(cnt > 0, csum / np.maximum(cnt, 1), np.nan), horizons)


def fourier(t, measured, horizons, *, omega: float, n_harmonics: int = 5, window_periods: float = 2.0,
            ridge: float = 1e-2) -> np.ndarray:
    """(H, F, n_markers) predictions of a per-point Fourier series refitted at every frame.

    The window reaches ``window_periods`` periods back from the point's newest measurement.
    The fit needs samples over at least one period and ``4 (2 n_harmonics + 1)`` samples in
    its window (occlusions leave gaps); a ridge keeps harmonics that gaps leave
    undetermined from extrapolating wildly. Before that it predicts nothing.
    """
    F, n = measured.shape
    window = window_periods * 2 * np.pi / omega
    n_terms = 2 * n_harmonics + 1
    theta = np.full((F, n, n_terms), np.nan)
    for m in range(n):
        fit = SlidingFourierFit(1, n_harmonics, omega, window, ridge=ridge)
        for k in range(F):
            if np.isfinite(measured[k, m]):
                fit.add(t[k], measured[k, m : m + 1])
            if len(fit) >= 4 * n_terms:
                theta[k, m] = fit.coefficients()[0]
    out = np.full((len(horizons), F, n), np.nan)
    phi = fourier_design(t, n_harmonics, omega)        # (F, n_terms) at the target times
    for h, lead in enumerate(horizons):
        j = lead_source_frames(t, lead)
        ok = np.flatnonzero(j >= 0)
        out[h, ok] = np.einsum("kmn,kn->km", theta[j[ok]], phi[ok])
    return out


def _fit_ar(x: np.ndarray, rows: np.ndarray, p: int, ridge: float) -> np.ndarray | None:
    """Ridge least-squares AR(p) with a constant on the given rows; None if unstable or short."""
    lags = np.stack([x[rows - i] for i in range(1, p + 1)], axis=1)
    y = x[rows]
    good = np.isfinite(y) & np.all(np.isfinite(lags), axis=1)
    if good.sum() <= 2 * p:
        return None
    A = np.column_stack([lags[good], np.ones(good.sum())])
    G = A.T @ A                                         # lags at 72 fps are nearly collinear: ridge
    G[np.diag_indices(p)] += ridge * np.trace(G[:p, :p]) / p
    c = np.linalg.solve(G, A.T @ y[good])
    comp = np.zeros((p, p))                             # stable: companion matrix inside the unit circle
    comp[0] = c[:p]
    comp[1:, :-1] = np.eye(p - 1)
    return c if np.abs(np.linalg.eigvals(comp)).max() < 1.0 else None


def autoregressive(t, measured, horizons, *, order: int = 8, window: int = 150, refit_every: int = 1,
                   ridge: float = 1e-4) -> np.ndarray:
    """(H, F, n_markers) predictions of a per-point AR(p) model with a constant.

    The model is fitted by ridge least squares on the last ``window`` frames (rows whose
    lags are all measured); a refit whose model is unstable (a root outside the unit
    circle) is discarded and the last stable model kept. It is iterated ``ceil(h / dt)``
    steps from the last ``order`` values (missing ones filled by the last measurement).
    Frames are assumed evenly spaced.
    """
    F, n = measured.shape
    dt = float(np.median(np.diff(t))) if F > 1 else 1.0
    steps = np.maximum(1, np.ceil(np.asarray(horizons) / dt - 1e-6).astype(int))  # as ahead_mm: t_j <= t_k - h
    filled, _ = _ffill(measured)
    out = np.full((len(horizons), F, n), np.nan)
    p = order
    for m in range(n):
        x, xf = measured[:, m], filled[:, m]
        coef = None
        for j in range(p, F):
            if coef is None or (j % refit_every == 0):
                lo = max(p, j - window + 1)
                rows = np.arange(lo, j + 1)
                if rows.size > 2 * p:
                    new = _fit_ar(x, rows, p, ridge)
                    if new is not None:  # an unstable or short refit keeps the last stable model
                        coef = new
            if coef is None or not np.isfinite(xf[j]):
                continue
            state = list(xf[j - p + 1 : j + 1][::-1])  # most recent first
            if not np.all(np.isfinite(state)):
                continue
            preds = {}
            for s in range(1, steps.max() + 1):
                nxt = float(np.dot(coef[:p], state) + coef[p])
                state = [nxt] + state[:-1]
                preds[s] = nxt
            for h, s in enumerate(steps):
                k = j + s
                if k < F:
                    out[h, k, m] = preds[s]
    return out


def baseline_predictions(t, measured, horizons, *, omega: float, fourier_window_periods: float = 2.0,
                         ar_window: int = 150) -> dict[str, np.ndarray]:
    """All four baselines, (H, F, n_markers) each, by name (:data:`BASELINE_NAMES`)."""
    return {
        "last value": last_value(t, measured, horizons),
        "mean value": mean_value(t, measured, horizons),
        "Fourier series": fourier(t, measured, horizons, omega=omega, window_periods=fourier_window_periods),
        "autoregressive": autoregressive(t, measured, horizons, window=ar_window),
    }
