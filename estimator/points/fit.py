"""Identification of the point model (:mod:`estimator.points.model`) from a training span.

:func:`fit_points` does, on the frames before ``train_until_s`` only:

1. **A spatial basis**: the principal components of the measured coordinates (x, y, z of
   each measurement marker), centred on their training mean. Markers that are not measured
   are read out by a least-squares regression of their training coordinates on the
   components (the only thing a point without a measurement can be predicted from).
2. **Fundamentals**: the cardiac one from the components' spectrum
   (:func:`estimator.online.frequency.find_fundamentals`), a respiratory candidate from the largest
   peak of the respiratory band, both refined by least squares of the Fourier fit.
3. **Orders by BIC** (closed form, two-stage least squares): the number of components ``K``
   (the rest of the coordinates' variance as white noise), the cardiac harmonics ``n_tp``,
   the respiratory harmonics ``n_tr`` with its sidebands ``n_sb`` (breathing's modulation of
   the heartbeat), and the AR order ``p`` of the residual. Each candidate's components are
   fitted by least squares (oscillators and a level), their residuals by an AR(p); the BIC
   counts every coefficient and the fundamentals. When BIC rejects the respiratory series the
   report says by how much.
4. **Noise for the objective**: ``sigma_theta`` (drift of the Fourier coefficients),
   ``sigma_level`` and ``sigma_v`` by

   - ``'ahead'`` (default): the mean squared 3-D error of the predictions at the given
     horizons (``fit_horizons_s``), out of sample: the structure is identified on the first
     ``validation_split`` of the span and the predictions are scored on the rest; or
   - ``'innovations'``: the innovation log-likelihood over the whole span.

   Then the coefficients are identified again on the whole span, with the noise kept.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from estimator.online.frequency import RESPIRATORY_BAND_HZ, find_fundamentals
from estimator.points.direct import DirectPredictor, Fold, fit_direct
from estimator.points.model import PointModel, component_blocks, oscillator_frequencies
from estimator.points.run import ahead_components, run_points

__all__ = ["fit_points", "PointFit", "OBJECTIVES", "default_fit_horizons_s", "MAX_AR_ORDER"]

OBJECTIVES = ("ahead", "innovations")
#: The longer lead the ``ahead`` objective scores when none are given, s (beside one frame).
FIT_LEAD_S = 0.4


def default_fit_horizons_s(t: np.ndarray) -> tuple[float, float]:
    """The leads the ``ahead`` objective scores when none are given: one frame step of ``t`` (its
    median) and :data:`FIT_LEAD_S`; the one home of this default (``membrane fit`` asks here)."""
    return (round(float(np.median(np.diff(np.asarray(t, float)))), 9), FIT_LEAD_S)
#: The largest AR order considered.
MAX_AR_ORDER = 24
_TP = (1, 2, 3, 5, 8)
_TR = (0, 1, 2, 3)
_SB = (0, 1)
_P = (0, 1, 2, 4, 8, 12, 16, 20)


@dataclass(frozen=True, eq=False)
class PointFit:
    """A fitted point model and how it was chosen."""

    model: PointModel
    objective: str
    objective_value: float
    evaluations: int
    seconds: float
    report: list

    def summary(self) -> str:
        return "\n".join(self.report)


def _design(tt: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    cols = [np.ones_like(tt)]
    for f in freqs:
        w = 2 * np.pi * f * tt
        cols += [np.cos(w), np.sin(w)]
    return np.column_stack(cols)


def _ar_fit(r: np.ndarray, p: int) -> tuple[np.ndarray, float, int]:
    """AR(p) coefficients of a residual series by least squares, its innovation variance and
    the number of samples it was fitted on."""
    if p == 0:
        return np.zeros(0), float(np.mean(r ** 2)), r.size
    A = np.column_stack([r[p - i - 1:r.size - i - 1] for i in range(p)])
    phi, *_ = np.linalg.lstsq(A, r[p:], rcond=None)
    e = r[p:] - A @ phi
    return phi, float(np.mean(e ** 2)), e.size


def _stable(phi: np.ndarray) -> np.ndarray:
    """Shrink AR coefficients until the companion matrix is stable (a least-squares AR can be
    marginally unstable on a short span; the filter then would not stay bounded)."""
    p = phi.size
    if p == 0:
        return phi
    for _ in range(60):
        C = np.zeros((p, p))
        C[0] = phi
        if p > 1:
            C[1:, :-1] = np.eye(p - 1)
        if np.max(np.abs(np.linalg.eigvals(C))) < 0.995:
            return phi
        phi = phi * 0.98
    return phi


def _components(Yc: np.ndarray):
    """Principal components of centred complete rows: directions (S_m, S_m) and variances."""
    _, s, vt = np.linalg.svd(Yc, full_matrices=False)
    return vt.T, s ** 2 / Yc.shape[0]


def _refine_frequencies(tt, scores, f_c, f_r, n_tp, n_tr):
    """Least-squares refinement of the fundamentals of the components' Fourier fit."""
    def cost(v):
        fc, fr = v[0], (v[1] if f_r is not None else None)
        A = _design(tt, oscillator_frequencies(fc, n_tp, fr, n_tr if fr else 0))
        c, *_ = np.linalg.lstsq(A, scores, rcond=None)
        return float(((A @ c - scores) ** 2).sum())

    x0 = [f_c] + ([f_r] if f_r is not None else [])
    res = minimize(cost, x0, method="Nelder-Mead", options=dict(xatol=1e-5, fatol=1e-10, maxiter=400))
    fc = float(res.x[0]) if abs(res.x[0] - f_c) < 0.05 * f_c else f_c
    fr = None if f_r is None else (float(res.x[1]) if abs(res.x[1] - f_r) < 0.3 * f_r else f_r)
    return fc, fr


def _structure(tt, scores, freqs, p):
    """Per component: least-squares coefficients (level, pairs), AR coefficients, innovation
    variance and Gaussian log-likelihood of the two-stage fit."""
    A = _design(tt, freqs)
    coef, *_ = np.linalg.lstsq(A, scores, rcond=None)
    resid = scores - A @ coef
    out = []
    for c in range(scores.shape[1]):
        phi, var, n = _ar_fit(resid[:, c], p)
        phi = _stable(phi)
        var = max(var, 1e-12)
        out.append((coef[:, c], phi, var, -0.5 * n * (math.log(2 * math.pi * var) + 1), n))
    return out


def _select(tt, scores, pc_var, f_c, f_r, orders, log):
    """Orders by BIC, in two stages: the periodic structure (n_tp, n_tr, n_sb) by the BIC of
    the components' Fourier fit alone (what the oscillators carry beyond a horizon, which an
    AR residual would otherwise absorb one step at a time), then the AR order p and the number
    of components K by the BIC of the two-stage fit. Returns (K, n_tp, n_tr, n_sb, p, table)."""
    n = tt.size
    S = scores.shape[1]
    table = []
    best = None
    # the periodic structure is judged on the components that carry the motion (95 % of the
    # variance): the others are noise, and counting their coefficients would reject every harmonic
    k_eff = int(np.searchsorted(np.cumsum(pc_var) / max(pc_var.sum(), 1e-300), 0.95) + 1)
    main = scores[:, :min(k_eff, S)]
    for n_tp, n_tr, n_sb in itertools.product(orders.get("n_tp", _TP), orders.get("n_tr", _TR if f_r else (0,)),
                                              orders.get("n_sb", _SB)):
        if (n_tr == 0 and n_sb) or (f_r is None and n_tr):
            continue
        freqs = oscillator_frequencies(f_c, n_tp, f_r, n_tr, n_sb)
        if 2 * freqs.size + 1 >= n // 4:
            continue
        st = _structure(tt, main, freqs, 0)
        k = 2 * freqs.size + 2
        bic = sum(-2 * ll + k * math.log(m) for _, _, _, ll, m in st) + (1 + (n_tr > 0)) * math.log(n)
        table.append(("periodic", bic, n_tp, n_tr, n_sb))
        if best is None or bic < best[0]:
            best = (bic, n_tp, n_tr, n_sb)
    if best is None:
        raise ValueError(f"the training span ({n} frames) is too short for any candidate structure")
    _, n_tp, n_tr, n_sb = best
    freqs = oscillator_frequencies(f_c, n_tp, f_r, n_tr, n_sb)
    best = None
    for p in orders.get("p", _P):
        if p > MAX_AR_ORDER or 2 * freqs.size + 1 + p >= n // 4:
            continue
        st = _structure(tt, scores, freqs, p)
        per = [(-2 * ll + (2 * freqs.size + 1 + p + 1) * math.log(m)) for _, _, _, ll, m in st]
        for K in orders.get("K", range(1, S + 1)):
            if K > S:
                continue
            rest = pc_var[K:]
            # the remaining coordinates' variance as white noise of one variance (the PPCA rest)
            if rest.size and rest.sum() > 0:
                v = max(float(rest.mean()), 1e-12)
                bic_rest = n * rest.size * (math.log(2 * math.pi * v) + 1) + math.log(n)
            else:
                bic_rest = 0.0
            bic = sum(per[:K]) + bic_rest + K * S * math.log(n) / 2
            table.append(("ar", bic, K, p))
            if best is None or bic < best[0]:
                best = (bic, K, p)
    if best is None:
        raise ValueError(f"the training span ({n} frames) is too short for an AR residual")
    return (best[1], n_tp, n_tr, n_sb, best[2]), table


def _assemble(tt, Ytr, measurement, M, t0, dt, f_c, f_r, n_tp, n_tr, n_sb, p, K, noise, info):
    """A point model from training coordinates ``Ytr`` (F, 3 M) and the chosen structure."""
    rows = np.concatenate([3 * m + np.arange(3) for m in measurement])
    mean = np.nanmean(Ytr, axis=0)
    complete = np.isfinite(Ytr[:, rows]).all(axis=1)
    Yc = (Ytr - mean)[complete]                        # centred, the frames that see every measured point
    V, pc_var = _components(Yc[:, rows])
    Bm = V[:, :K]
    scores = Yc[:, rows] @ Bm
    tt = tt[complete] - t0
    freqs = oscillator_frequencies(f_c, n_tp, f_r, n_tr, n_sb)
    st = _structure(tt, scores, freqs, p)
    basis = np.zeros((3 * M, K))
    basis[rows] = Bm
    resid_var = np.zeros(3 * M)
    recon = scores @ Bm.T
    resid_var[rows] = np.mean((Yc[:, rows] - recon) ** 2, axis=0)
    for m in range(M):
        if m in measurement:
            continue
        r3 = 3 * m + np.arange(3)
        ok = np.isfinite(Yc[:, r3]).all(axis=1)
        if ok.sum() < max(2 * K, 10):
            raise ValueError(f"marker {m} is not measured and has {int(ok.sum())} training frames: too few to learn "
                             "how it follows the measured ones")
        coef, *_ = np.linalg.lstsq(scores[ok], Yc[ok][:, r3], rcond=None)
        basis[r3] = coef.T
        resid_var[r3] = np.mean((Yc[ok][:, r3] - scores[ok] @ coef) ** 2, axis=0)
    state0 = np.zeros((K, 2 * freqs.size + 1))
    ar = np.zeros((K, p))
    sig = np.zeros(K)
    for c, (coef, phi, var, _, _) in enumerate(st):
        state0[c, 0:2 * freqs.size:2] = coef[1::2]
        state0[c, 1:2 * freqs.size:2] = -coef[2::2]        # (a cos + b sin) is the pair (a, -b) at t0
        state0[c, -1] = coef[0]
        ar[c] = phi
        sig[c] = math.sqrt(var)
    mean = np.where(np.isfinite(mean), mean, 0.0)
    return PointModel(dt_s=dt, t0_s=t0, f_cardiac_hz=f_c, f_resp_hz=f_r if n_tr else None, n_tp=n_tp,
                      n_tr=n_tr if f_r else 0, n_sb=n_sb if (f_r and n_tr) else 0, measurement=tuple(measurement),
                      mean_mm=mean, basis=basis, residual_var_mm2=resid_var, ar=ar, sigma_ar_mm=sig,
                      state0=state0, sigma_theta=noise[0], sigma_level=noise[1], sigma_v_mm=noise[2], info=info)


def _ahead_score(model, t, pos, horizons, score_from):
    """Mean squared 3-D error of the predictions at ``horizons`` at the measurement markers,
    over frames from ``score_from``."""
    run = run_points(model, t, pos, horizons_s=horizons)
    meas = list(model.measurement)
    e = run.ahead_mm[:, score_from:, meas] - pos[None, score_from:, meas]
    e = e[np.isfinite(e).all(axis=-1)]
    return float((e ** 2).sum(axis=-1).mean()) if e.size else float("inf")


def fit_points(t, position_mm, measurement, *, train_until_s: float | None = None, objective: str = "ahead",
               fit_horizons_s=None, orders: dict | None = None, validation_split: float = 0.7,
               max_evaluations: int = 150, direct: bool = True, log=print) -> PointFit:
    """Identify a point model from the frames before ``train_until_s`` (all frames: None).

    Parameters
    ----------
    t : ndarray of shape (F,)
        Uniform frame times, s.
    position_mm : ndarray of shape (F, M, 3)
        Marker positions, NaN where missing.
    measurement : sequence of int
        The markers the model measures (at least one).
    objective : {'ahead', 'innovations'}
    fit_horizons_s : sequence of float
        Horizons of the ``'ahead'`` objective, s (default :func:`default_fit_horizons_s`: one frame and 0.4 s).
    orders : dict, optional
        Candidate lists to search instead of the defaults: keys ``K``, ``n_tp``, ``n_tr``,
        ``n_sb``, ``p`` (a single value each fixes that order).
    direct : bool
        Also the direct predictions at each lead (:mod:`estimator.points.direct`), their weights
        chosen on the held-back part of the span (``validation_split``) against a model identified
        on the part before it.
    """
    t0c = time.perf_counter()
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if not (isinstance(max_evaluations, int) and max_evaluations >= 1):
        raise ValueError(f"max_evaluations must be an integer >= 1, got {max_evaluations!r}")
    t = np.asarray(t, dtype=np.float64)
    pos = np.asarray(position_mm, dtype=np.float64)
    F, M = pos.shape[:2]
    measurement = tuple(int(m) for m in measurement)
    if not measurement or any(not 0 <= m < M for m in measurement):
        raise ValueError(f"measurement markers must be in 0..{M - 1}, got {list(measurement)}")
    train = np.ones(F, bool) if train_until_s is None else t < float(train_until_s)
    n_tr_frames = int(train.sum())
    if n_tr_frames < 50:
        raise ValueError(f"the training span has {n_tr_frames} frames; the point model needs at least 50")
    dt = float(np.median(np.diff(t[train])))
    if fit_horizons_s is None:
        fit_horizons_s = default_fit_horizons_s(t)
    horizons = tuple(float(h) for h in np.atleast_1d(fit_horizons_s))
    if not horizons or any(not (math.isfinite(h) and 0 <= h < 0.5 * (t[train][-1] - t[0])) for h in horizons):
        raise ValueError(f"fit horizons must be >= 0 s and shorter than half the training span, got {list(horizons)}")
    orders = {k: (tuple(v) if np.ndim(v) else (int(v),)) for k, v in (orders or {}).items()}
    unknown = set(orders) - {"K", "n_tp", "n_tr", "n_sb", "p"}
    if unknown:
        raise ValueError(f"unknown orders {sorted(unknown)}")
    Y = pos.reshape(F, 3 * M)
    report = []

    def say(msg):
        report.append(msg)
        log(msg)

    def identify(span):
        """Fundamentals and orders on the frames ``span`` (a bool mask)."""
        tt = t[span]
        Ytr = Y[span]
        rows = np.concatenate([3 * m + np.arange(3) for m in measurement])
        complete = np.isfinite(Ytr[:, rows]).all(axis=1)
        if complete.sum() < 50:
            raise ValueError(f"only {int(complete.sum())} training frames see every measurement marker; need 50")
        Yc = Ytr[complete][:, rows] - np.nanmean(Ytr[:, rows], axis=0)
        V, pc_var = _components(Yc)
        scores = Yc @ V
        w = scores * np.sqrt(pc_var / max(pc_var.sum(), 1e-300))[None, :] / np.maximum(scores.std(0), 1e-12)
        fund = find_fundamentals(tt[complete], w)
        f_c = float(fund.cardiac_hz)
        span_s = tt[-1] - tt[0]
        f_r = fund.respiratory_hz
        if f_r is None:                               # a candidate for BIC: the band's largest peak
            lo = max(RESPIRATORY_BAND_HZ[0], 2.0 / span_s)
            sp = np.abs(np.fft.rfft(scores - scores.mean(0), 8 * scores.shape[0], axis=0)) ** 2
            fr = np.fft.rfftfreq(8 * scores.shape[0], dt)
            sel = (fr >= lo) & (fr <= RESPIRATORY_BAND_HZ[1])
            f_r = float(fr[sel][np.argmax(sp[sel].sum(1))]) if sel.any() else None
        tc = tt[complete] - tt[0]
        f_c, f_r = _refine_frequencies(tc, scores, f_c, f_r, 5, 2)
        (K, n_tp, n_tr, n_sb, p), table = _select(tc, scores, pc_var, f_c, f_r, orders, log)
        return f_c, f_r, K, n_tp, n_tr, n_sb, p, table

    f_c, f_r, K, n_tp, n_tr, n_sb, p, table = identify(train)
    periodic = [r for r in table if r[0] == "periodic"]
    best_bic = min(r[1] for r in periodic)
    say(f"fundamentals: cardiac {f_c:.4f} Hz" + (f", respiratory candidate {f_r:.4f} Hz" if f_r else ""))
    say(f"orders by BIC: K = {K} of {3 * len(measurement)} components, n_tp = {n_tp}, n_tr = {n_tr}, n_sb = {n_sb}, "
        f"AR p = {p}")
    if f_r is not None and n_tr == 0:
        with_r = [r for r in periodic if r[3] > 0]
        if with_r:
            d = min(r[1] for r in with_r) - best_bic
            say(f"respiration rejected: the best model with a respiratory series at {f_r:.4f} Hz has a periodic "
                f"BIC {d:.1f} "
                "higher (its coefficients do not pay for themselves on this span)")
    elif f_r is None:
        say("no respiratory candidate: the training span holds fewer than two periods of the respiratory band")
    info = dict(orders=dict(K=K, n_tp=n_tp, n_tr=n_tr, n_sb=n_sb, p=p), bic=best_bic, objective=objective,
                fit_horizons_s=list(horizons), train_until_s=train_until_s, train_frames=n_tr_frames)
    tt = t[train]
    t0 = float(tt[0])
    evaluations = 0

    def model_on(span_mask, x):
        return _assemble(t[span_mask], Y[span_mask], measurement, M, t0, dt, f_c, f_r, n_tp, n_tr, n_sb, p, K,
                         tuple(np.exp(x)), info)

    sub = train.copy()
    cut = int(np.flatnonzero(train)[int(validation_split * n_tr_frames)])
    sub[cut:] = False
    score_pos = np.where(train[:, None, None], pos, np.nan)
    Ym = Y[train][:, np.concatenate([3 * m + np.arange(3) for m in measurement])]
    scale = float(np.sqrt(np.nanmean(np.nanvar(Ym, axis=0))))          # the motion's RMS amplitude per coordinate
    x0 = np.log([0.01 * scale + 1e-6, 0.01 * scale + 1e-6, 0.02 * scale + 1e-6])
    lo, hi = np.log(1e-6 * scale + 1e-9), np.log(10 * scale + 1e-6)

    def cost(x):
        nonlocal evaluations
        evaluations += 1
        x = np.clip(x, lo, hi)
        if objective == "ahead":
            m = model_on(sub, x)
            return _ahead_score(m, t[train], score_pos[train], horizons, cut - int(np.flatnonzero(train)[0]))
        m = model_on(train, x)
        return -run_points(m, t[train], score_pos[train]).total_log_likelihood

    # a coarse grid first (the objective has flat stretches and several valleys), then simplex
    grid = [np.log([a * scale + 1e-6, b * scale + 1e-6, c * scale + 1e-6])
            for a in (1e-3, 0.03, 0.3) for b in (1e-3, 0.03) for c in (1e-3, 0.03, 0.3)]
    n_grid = min(len(grid), max(1, max_evaluations // 3))
    costs = [cost(g) for g in grid[:n_grid]]
    x0 = grid[int(np.argmin(costs))]
    simplex = np.array([x0] + [x0 + 1.5 * np.eye(3)[i] for i in range(3)])
    res = minimize(cost, x0, method="Nelder-Mead",
                   options=dict(maxfev=max(1, max_evaluations - n_grid), initial_simplex=simplex, xatol=0.05,
                                fatol=1e-9 if objective == "ahead" else 1e-3))
    x = np.clip(res.x, lo, hi)
    model = model_on(train, x)
    # the tracked cardiac phase, where it predicts the held-back frames better (its cost: one run)
    sub_model = model_on(sub, x)
    scores = {tp: _ahead_score(sub_model.replace(track_phase=tp), t[train], score_pos[train], horizons,
                               cut - int(np.flatnonzero(train)[0])) for tp in (False, True)}
    track = bool(scores[True] < scores[False])
    model, sub_model = model.replace(track_phase=track), sub_model.replace(track_phase=track)
    say(f"cardiac phase {'tracked' if track else 'fixed'}: held-back RMS 3-D error at the fit horizons "
        f"{math.sqrt(scores[True]):.4f} mm tracked, {math.sqrt(scores[False]):.4f} mm fixed")
    info["track_phase"] = track
    val = float(min(res.fun, min(costs)))
    say(f"noise by the {objective!r} objective ({evaluations} evaluations): sigma_theta = {model.sigma_theta:.4g}, "
        f"sigma_level = {model.sigma_level:.4g} mm/sqrt(s), sigma_v = {model.sigma_v_mm:.4g} mm; "
        + (f"held-back RMS 3-D error at {[round(h, 4) for h in horizons]} s: {math.sqrt(val):.4f} mm"
           if objective == "ahead" else f"log-likelihood {-val:.2f}"))
    info["objective_value"] = val
    if direct:
        model = model.replace(direct=_direct(model, sub_model, t[train], score_pos[train], Y[train],
                                             cut - int(np.flatnonzero(train)[0]), say))
        info["direct"] = {"leads": list(model.direct.leads), "weights": model.direct.weights.round(3).tolist()}
    return PointFit(model, objective, val, evaluations, time.perf_counter() - t0c, report)


def _direct(model: PointModel, sub_model: PointModel, t, pos, Y, cut: int, log) -> DirectPredictor:
    """The direct predictors of ``model`` (:func:`estimator.points.direct.fit_direct`), their
    regularisation and weights chosen on the frames from ``cut`` on, predicted by regressions trained
    before it and by ``sub_model``'s filter (identified on the frames before ``cut``)."""
    F, M = pos.shape[:2]
    full = run_points(model, t, pos)
    run = run_points(sub_model, t, pos)
    post = run.posterior_mm.reshape(F, 3 * M)
    Phi = component_blocks(sub_model)[0]

    def disp(lead, frames):
        ang = None if run.angles is None else run.angles[frames]
        at = sub_model.mean_mm + ahead_components(sub_model, Phi, run.posterior_states[frames], ang, lead) @ sub_model.basis.T
        return at - post[frames]

    held = Fold(frames=np.arange(cut, F), post=post, disp=disp)
    return fit_direct(Y, full.posterior_mm.reshape(F, 3 * M), [held], model.measurement, M, model.dt_s,
                      1.0 / (model.f_cardiac_hz * model.dt_s), log=log)
