"""Direct predictions at each lead on top of the point model's filter (stacking).

The point model's filter (:mod:`estimator.points.model`) predicts by its transition: oscillators at
fixed frequencies and an AR residual. A real heart's beats are irregular and its rate drifts, so at
the leads a motion-compensation loop needs (0.04-1.6 s) the recent trajectory says more than the
oscillators. For each lead ``n`` (frames) of a grid, each marker's displacement ``y_{k+n} - x_k``
from its filtered position ``x_k`` is predicted by a combination of three predictors:

- the filter's own prediction (its transition to the ``n``-th power);
- a ridge regression on the features below;
- a kernel ridge regression on them (a Gaussian kernel: the posterior mean of a Gaussian process
  on the features, Rasmussen and Williams 2006, Ch. 2), which follows the beat's non-linear shape.

The features at frame ``k`` are the filtered positions of the measured markers there and their
trajectory relative to them (:data:`LAGS` frames before: the filter's posterior, so gaps are filled) and the filtered
positions a whole number of cardiac periods before the predicted frame (the motion a beat before
at the same phase, the period taken causally from the trajectory's autocorrelation over the last
:data:`PERIOD_WINDOW` frames). Everything at frame ``k`` comes from data up to ``k``: causal.

The combination's weights (non-negative, summing to one: stacking, Breiman 1996) and each
predictor's regularisation are chosen on the held-back part of the training span with the
predictors trained on the part before it (the filter too: a point model identified on that part
only), then the regressions are trained again on the whole span. The same is done for the
*position now* of markers that are not measured (lead 0), from the measured ones: a spatial
read-out with lags, where the points move with a phase lag between them.

    direct = fit_direct(t, measured_mm, posterior_mm, filter_ahead, measurement, split=..., period=...)
    ahead = direct.predict(posterior_run_mm, filter_ahead_run, leads)
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

__all__ = ["DirectPredictor", "Fold", "LEAD_GRID", "fit_direct", "causal_period", "PERIOD_WINDOW"]

#: The leads (frames) the direct predictors are trained at; others are interpolated between them.
LEAD_GRID = (1, 2, 3, 5, 7, 10, 14, 20, 28, 40, 56, 80, 100)
#: Frames of the trajectory the cardiac period is taken from (6 s at 25 Hz: several beats).
PERIOD_WINDOW = 150
#: Cardiac band for the period, Hz.
_BAND_HZ = (0.6, 3.5)
#: The candidates of each predictor's regularisation (features standardised).
RIDGE_LAMBDAS = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
KERNEL_GRID = tuple((g, lam) for g in (0.3, 1.0, 3.0) for lam in (0.03, 0.1, 0.3, 1.0))
PREDICTORS = ("filter", "ridge", "kernel")


#: The period is looked for every this many frames, and held in between (it changes slowly).
PERIOD_STRIDE = 5


def causal_period(x: np.ndarray, dt: float, default: float, window: int = PERIOD_WINDOW,
                  stride: int = PERIOD_STRIDE) -> np.ndarray:
    """The cardiac period (frames) at each frame from the frames before it and itself: the
    largest autocorrelation peak in the cardiac band of ``x`` (F, C; each column normalised over
    the window) over the last ``window`` frames, refined by a parabola, looked for every ``stride``
    frames and held until the next look; ``default`` where none is clear (the first 1.5 periods, a
    flat spectrum)."""
    x = np.asarray(x, float)
    F = x.shape[0]
    out = np.full(F, float(default))
    lo = max(int(np.ceil(1.0 / (_BAND_HZ[1] * dt))), 2)
    z = np.where(np.isfinite(x), x, 0.0)
    last = float(default)
    for k in range(F):
        out[k] = last                                      # held until a look finds one
        if k % stride:
            continue
        a = max(0, k - window + 1)
        seg = z[a:k + 1]
        n = seg.shape[0]
        hi = int(min(n / 1.5, 1.0 / (_BAND_HZ[0] * dt)))
        if hi <= lo + 2:
            continue
        seg = seg - seg.mean(axis=0)
        sd = seg.std(axis=0)
        seg = seg / np.where(sd > 0, sd, 1.0)               # each column its own weight, from the window only
        f = np.fft.rfft(seg, 2 * n, axis=0)
        ac = np.fft.irfft((f * np.conj(f)).real, axis=0)[:n].sum(axis=1) / np.maximum(n - np.arange(n), 1)
        if ac[0] <= 0:
            continue
        part = ac[lo:hi + 1]
        i = int(np.argmax(part))
        if i == 0 or i == part.size - 1 or part[i] < 0.3 * ac[0]:
            continue
        p0, p1, p2 = part[i - 1], part[i], part[i + 1]
        den = p0 - 2 * p1 + p2
        last = out[k] = lo + i + (0.5 * (p0 - p2) / den if den != 0 else 0.0)
    return out


#: The frames before the frame its trajectory is read at (sparser further back: fewer features).
LAGS = (1, 2, 3, 5, 8, 12, 18)


def _features(post: np.ndarray, period: np.ndarray, lead: int, lags: tuple, n_periods: int, rows: np.ndarray,
              frames: np.ndarray) -> np.ndarray:
    """Features (len(frames), d) of the filtered trajectory ``post`` (F, 3M) at ``frames``: the
    measured coordinates ``rows`` at the frame, ``lags`` frames before it and a whole
    number of periods before ``frame + lead``, the latter relative to the frame's own."""
    now = post[frames][:, rows]
    cols = [now]
    for j in lags:
        cols.append(post[np.maximum(frames - j, 0)][:, rows] - now)
    F = post.shape[0]
    for p in range(1, n_periods + 1):
        T = period[frames]
        m = np.maximum(np.ceil(lead / T - 1e-9), 1.0) + (p - 1)      # whole periods back, at or before the frame
        idx = np.clip(frames + lead - m * T, 0.0, frames.astype(float))
        i0 = np.minimum(np.floor(idx).astype(int), F - 2)
        w = (idx - i0)[:, None]
        cols.append(post[i0][:, rows] * (1 - w) + post[i0 + 1][:, rows] * w - now)
    return np.hstack(cols) if cols else np.zeros((frames.size, 0))


def _ridge(Z: np.ndarray, Y: np.ndarray, lam: float) -> np.ndarray:
    """Ridge coefficients (d + 1, q) of standardised features ``Z`` (with an unpenalised intercept)."""
    A = np.hstack([Z, np.ones((Z.shape[0], 1))])
    R = lam * np.eye(A.shape[1])
    R[-1, -1] = 1e-9
    return np.linalg.solve(A.T @ A + R, A.T @ Y)


def _kernel(A: np.ndarray, B: np.ndarray, gamma: float) -> np.ndarray:
    d2 = (A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * A @ B.T
    return np.exp(-gamma * np.maximum(d2, 0.0) / max(A.shape[1], 1))


class _Regressions:
    """The ridge and kernel predictors of one lead, trained on ``(Z, Y)``."""

    def __init__(self, Z, Y, lam, kern):
        self.mu, self.sd = Z.mean(0), Z.std(0) + 1e-9
        Zs = (Z - self.mu) / self.sd
        self.W = _ridge(Zs, Y, lam)
        self.gamma, lk = kern
        self.Z, self.ym = Zs, Y.mean(0)
        K = _kernel(Zs, Zs, self.gamma)
        self.alpha = np.linalg.solve(K + lk * np.eye(K.shape[0]), Y - self.ym)

    def ridge(self, Z):
        Zs = (Z - self.mu) / self.sd
        return np.hstack([Zs, np.ones((Zs.shape[0], 1))]) @ self.W

    def kernel(self, Z):
        return self.ym + _kernel((Z - self.mu) / self.sd, self.Z, self.gamma) @ self.alpha


@dataclass(frozen=True, eq=False)
class DirectPredictor:
    """What :func:`fit_direct` chose: stored in the point model's parameters file, the regressions
    trained again from the stored training trajectory when the model is loaded.

    Attributes
    ----------
    leads : tuple of int
        The grid of leads, frames (0: the position now of the markers not measured).
    lags : tuple of int
        The frames before each frame that its trajectory is read at.
    n_periods : int
        The whole periods before the predicted frame read.
    rows : tuple of int
        The measured coordinates (3 per measured marker).
    targets : tuple of int
        The coordinates each lead predicts (lead 0: those of the markers not measured).
    train_post_mm, train_measured_mm : ndarray of shape (F_train, 3 M)
        The filtered trajectory (features) and the measurements (targets) of the training span.
    train_period : ndarray of shape (F_train,)
        The causal period (frames) over the training span.
    ridge_lambda, kernel_gamma, kernel_lambda : tuple of float, one per lead
    weights : ndarray of shape (n_leads, 3)
        The weights of (filter, ridge, kernel) at each lead.
    default_period : float
        The period (frames) where the trajectory gives none: the model's cardiac fundamental.
    """

    leads: tuple
    lags: tuple
    n_periods: int
    rows: tuple
    targets: tuple
    train_post_mm: np.ndarray
    train_measured_mm: np.ndarray
    train_period: np.ndarray
    ridge_lambda: tuple
    kernel_gamma: tuple
    kernel_lambda: tuple
    weights: np.ndarray
    default_period: float

    def __post_init__(self):
        for name in ("train_post_mm", "train_measured_mm", "train_period", "weights"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        for name in ("leads", "rows", "targets", "lags"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        n = len(self.leads)
        ok = (self.weights.shape == (n, 3) and len(self.ridge_lambda) == n == len(self.kernel_gamma)
              == len(self.kernel_lambda) and self.train_post_mm.shape == self.train_measured_mm.shape
              and self.train_period.shape == self.train_post_mm.shape[:1] and len(self.lags) >= 1 and min(self.lags) >= 1
              and self.n_periods >= 0 and np.all(np.isfinite(self.weights)) and np.all(self.weights >= 0)
              and np.isfinite(self.default_period) and self.default_period > 0)
        if not ok:
            raise ValueError("point model: the direct predictors' arrays do not fit together")
        object.__setattr__(self, "_trained", {})

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else list(v) if isinstance(v, tuple) else v)
                for k, v in ((f, getattr(self, f)) for f in self.__dataclass_fields__)}

    @classmethod
    def from_mapping(cls, data: dict) -> DirectPredictor:
        if not isinstance(data, dict) or set(data) != set(cls.__dataclass_fields__):
            raise ValueError(f"the point model's direct predictors need the keys {sorted(cls.__dataclass_fields__)}")
        return cls(**{k: (tuple(v) if k in ("ridge_lambda", "kernel_gamma", "kernel_lambda") else v)
                      for k, v in data.items()})

    def _targets_of(self, lead: int) -> np.ndarray:
        return np.asarray(self.targets if lead == 0 else np.arange(self.train_post_mm.shape[1]), int)

    def _regressions(self, i: int) -> _Regressions:
        hit = self._trained.get(i)
        if hit is None:
            lead = self.leads[i]
            Z, Y = _training_pairs(self.train_post_mm, self.train_measured_mm, self.train_period, lead, self.lags,
                                   self.n_periods, np.asarray(self.rows), self._targets_of(lead),
                                   np.arange(self.train_post_mm.shape[0]))
            hit = self._trained[i] = _Regressions(Z, Y, self.ridge_lambda[i],
                                                  (self.kernel_gamma[i], self.kernel_lambda[i]))
        return hit

    def period(self, post: np.ndarray, dt: float) -> np.ndarray:
        """The causal period (frames) of a run's filtered trajectory (F, 3M)."""
        return causal_period(post[:, list(self.rows)], dt, self.default_period)

    def predict(self, post: np.ndarray, period: np.ndarray, filter_disp: dict, lead: int,
                frames: np.ndarray) -> np.ndarray:
        """The combined displacement (len(frames), q) at grid ``lead`` from each of ``frames`` (the
        source frames), ``q`` the lead's target coordinates; ``filter_disp[lead]`` the filter's own
        displacement there (len(frames), q)."""
        i = self.leads.index(lead)
        w = self.weights[i]
        reg = self._regressions(i)
        Z = _features(post, period, lead, self.lags, self.n_periods, np.asarray(self.rows), frames)
        out = w[0] * filter_disp[lead]
        if w[1] > 0:
            out = out + w[1] * reg.ridge(Z)
        if w[2] > 0:
            out = out + w[2] * reg.kernel(Z)
        return out


def _training_pairs(post, measured, period, lead, lags, n_periods, rows, targets, frames):
    """Features and targets (displacements of ``targets`` from the filtered positions) of the
    ``frames`` whose target frame lies in the span and is measured."""
    F = post.shape[0]
    k = frames[(frames >= max(lags)) & (frames + lead < F)]
    Y = measured[k + lead][:, targets] - post[k][:, targets]
    ok = np.isfinite(Y).all(axis=1)
    k = k[ok]
    return _features(post, period, lead, lags, n_periods, rows, k), Y[ok]


def _convex_weights(C: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The weights ``w >= 0``, ``sum(w) = 1`` minimising ``|y - C w|`` (the sum a heavily weighted
    extra row, Lawson and Hanson's non-negative least squares)."""
    big = 1e3 * max(float(np.sqrt(np.mean(C * C))), 1e-12) * np.sqrt(C.shape[0])
    w, _ = nnls(np.vstack([C, np.full((1, C.shape[1]), big)]), np.append(y, big))
    return w / w.sum() if w.sum() > 0 else np.eye(C.shape[1])[0]


@dataclass(frozen=True, eq=False)
class Fold:
    """One fold of the training span: its held-out ``frames``, the filtered trajectory of a point
    model identified on the other frames (``post``, (F, 3 M)) and that filter's displacement at a
    lead from given frames (``disp(lead, frames) -> (len(frames), 3 M)``)."""

    frames: np.ndarray
    post: np.ndarray
    disp: object


def fit_direct(measured: np.ndarray, post_full: np.ndarray, folds: list, measurement: tuple, n_markers: int,
               dt: float, default_period: float, *, leads=LEAD_GRID, lags: tuple = LAGS, n_periods: int = 3,
               log=print) -> DirectPredictor:
    """Choose and train the direct predictors on a training span.

    The regularisation of each regression and the weights of the combination are chosen on
    ``folds`` (the held-back end of the span, in :func:`estimator.points.fit.fit_points`): each
    fold's held-out frames are predicted by regressions trained on the other frames (away from the
    fold by the lead and the lags, so that no target is seen) and by the filter of a model
    identified without them; then the regressions are trained on the whole span. (A blocked
    three-fold cross-validation over the whole span was measured too: it chose worse weights on the
    phantom and the same on the in-vivo training span; see the changelog.)

    Parameters
    ----------
    measured : ndarray of shape (F, 3 M)
        The training span's measured coordinates (NaN where missing): the targets.
    post_full : ndarray of shape (F, 3 M)
        The filtered trajectory of the final model over the span (every marker read out as in a run).
    folds : list of Fold
    measurement : tuple of int
        The measured markers (their coordinates are the features; the others are lead 0's targets).
    """
    F = measured.shape[0]
    rows = np.concatenate([3 * m + np.arange(3) for m in measurement])
    others = np.setdiff1d(np.arange(3 * n_markers), rows)
    shortest = min(f.frames.size for f in folds)
    leads = tuple(int(n) for n in leads if 0 < n < 0.5 * shortest)
    if others.size:
        leads = (0, *leads)
    period_full = causal_period(post_full[:, rows], dt, default_period)
    periods = [causal_period(f.post[:, rows], dt, default_period) for f in folds]
    chosen = {"lam": [], "gamma": [], "klam": [], "w": []}
    for lead in leads:
        targets = others if lead == 0 else np.arange(3 * n_markers)
        gap = lead + max(lags)
        parts = []
        for fold, period in zip(folds, periods):
            lo, hi = fold.frames.min(), fold.frames.max()
            away = np.arange(F)
            away = away[(away + lead < lo - max(lags)) | (away > hi + gap)]
            Zt, Yt = _training_pairs(fold.post, measured, period, lead, lags, n_periods, rows, targets, away)
            kv = fold.frames[(fold.frames >= max(lags)) & (fold.frames + lead <= hi)]
            kv = kv[np.isfinite(measured[kv + lead][:, targets] - fold.post[kv][:, targets]).all(axis=1)]
            if Zt.shape[0] < 30 or kv.size < 10:
                continue
            Zv = _features(fold.post, period, lead, lags, n_periods, rows, kv)
            Yv = measured[kv + lead][:, targets] - fold.post[kv][:, targets]
            mu, sd = Zt.mean(0), Zt.std(0) + 1e-9
            parts.append(((Zt - mu) / sd, Yt, (Zv - mu) / sd, Yv, fold.disp(lead, kv)[:, targets]))
        if not parts:
            chosen["lam"].append(100.0), chosen["gamma"].append(1.0), chosen["klam"].append(0.3)
            chosen["w"].append((1.0, 0.0, 0.0))
            continue
        Yv_all = np.vstack([p[3] for p in parts])

        def ridge_v(lam):
            return np.vstack([np.hstack([Zv, np.ones((len(Zv), 1))]) @ _ridge(Zt, Yt, lam) for Zt, Yt, Zv, _, _ in parts])

        def kernel_v(g, lk):
            return np.vstack([Yt.mean(0) + _kernel(Zv, Zt, g) @ np.linalg.solve(_kernel(Zt, Zt, g) + lk * np.eye(len(Zt)),
                                                                                Yt - Yt.mean(0))
                              for Zt, Yt, Zv, _, _ in parts])

        lam = min(RIDGE_LAMBDAS, key=lambda v: float(np.mean((ridge_v(v) - Yv_all) ** 2)))
        g, lk = min(KERNEL_GRID, key=lambda gk: float(np.mean((kernel_v(*gk) - Yv_all) ** 2)))
        C = np.stack([np.vstack([p[4] for p in parts]).ravel(), ridge_v(lam).ravel(), kernel_v(g, lk).ravel()], axis=1)
        w = _convex_weights(C, Yv_all.ravel())
        if os.environ.get("DIRECT_DEBUG"):
            print("lead", lead, "mse filter/ridge/kernel", [round(float(np.mean((c - Yv_all.ravel()) ** 2)), 4)
                                                             for c in C.T], "w", np.round(w, 3))
        chosen["lam"].append(float(lam)), chosen["gamma"].append(float(g)), chosen["klam"].append(float(lk))
        chosen["w"].append(tuple(float(v) for v in w))
    direct = DirectPredictor(leads=leads, lags=tuple(lags), n_periods=n_periods, rows=tuple(rows), targets=tuple(others),
                             train_post_mm=post_full, train_measured_mm=measured, train_period=period_full,
                             ridge_lambda=tuple(chosen["lam"]), kernel_gamma=tuple(chosen["gamma"]),
                             kernel_lambda=tuple(chosen["klam"]), weights=np.array(chosen["w"]),
                             default_period=float(default_period))
    log("direct predictors (weights of filter / ridge / kernel, chosen on the held-back frames): "
        + ", ".join(f"{n}: {w[0]:.2f}/{w[1]:.2f}/{w[2]:.2f}" for n, w in zip(leads, direct.weights)))
    return direct
