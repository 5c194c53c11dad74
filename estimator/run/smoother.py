"""Fixed-interval smoothing: every frame's state from all frames of a run (Rauch, Tung and
Striebel 1965).

The forward pass is the filter itself (the numpy path, which gives the transitions it uses);
it keeps each frame's prior and posterior and the transition into the frame. The backward
pass is the RTS recursion

    C_k = P_k Phi_{k+1}^T (P^-_{k+1})^{-1},
    x^s_k = x_k + C_k (x^s_{k+1} - x^-_{k+1}),
    P^s_k = P_k + C_k (P^s_{k+1} - P^-_{k+1}) C_k^T,

with ``C_k`` from a Cholesky solve (not an inverse). Missing and gated measurements need
nothing special: they are absent from the forward pass. Where the filter restarted its
excitation states (an acquisition of the fundamentals: a new model from that frame on) or
started afresh after a pause longer than ``max_gap_s``, the run is smoothed in segments, each
from its own frames. Where a tracked fundamental's reference moved after a frame's update (a
rebin: the state becomes the deviation from the new reference), that frame's prior is
re-expressed alike, so that ``x^s - x^-`` compares like with like (else the reference's step
would enter the smoothed deviation of the frames before).

The compiled path (:func:`estimator.filter.kernel_rts.smooth_segment`) gives the same numbers through
the equivalent adjoint recursion (the modified Bryson-Frazier form), from what the compiled
forward run keeps: each frame's posterior covariance, its update's whitened gain and its
transition's blocks.

Memory (:func:`smoother_bytes`): the numpy path keeps three (F, n, n) float64 arrays, ``24 F n^2``
bytes (about 100 MB for a 20 s run at 72 fps with the paper's 53 states); the compiled path one
packed triangle of each posterior covariance and the update's rows of the offered measurements,
about 2.4 times less.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from common.threads import one_blas_thread
from estimator.filter.estimator import MembraneEstimator, modal_std
from estimator.filter.frames import StoreTooLarge
from estimator.filter.kernel import Workspace
from estimator.filter.kernel_rts import smooth_segment
from estimator.model.config import MembraneConfig
from estimator.run.filter_run import run_filter

__all__ = ["Smoothed", "smooth", "filter_and_smooth", "smoother_bytes", "rts_backward"]

#: The default bound on the smoother's memory, bytes.
MAX_BYTES = 2 * 1024**3


@dataclass(frozen=True, eq=False)
class Smoothed:
    """A smoothed run.

    Attributes
    ----------
    t : ndarray of shape (F,)
    mean_mm, std_mm : ndarray of shape (F, n_markers)
        The smoothed deflection every marker's measurement would show (with its rest offset
        and the residual frame, when the model has them), and its standard deviation.
    states : ndarray of shape (F, n_state)
        Smoothed state means.
    segments : list of (start, stop)
        Frame ranges smoothed independently (a restart of the excitation between them).
    alpha_cov : ndarray of shape (F, N_R, N_R) or None
        Smoothed covariance of the modal amplitudes (when asked for: the deflection's
        standard deviation anywhere).
    """

    t: np.ndarray
    mean_mm: np.ndarray
    std_mm: np.ndarray
    states: np.ndarray
    segments: list
    alpha_cov: np.ndarray | None = None


def smoother_bytes(n_frames: int, config: MembraneConfig, backend: str | None = None) -> int:
    """Memory the smoother of a run of ``n_frames`` keeps, bytes, on ``backend`` (as
    :class:`MembraneEstimator`'s: the compiled kernel where numba is installed)."""
    est = MembraneEstimator(config, backend=backend)
    return _kept_bytes(int(n_frames), est.n_state, est)


def rts_backward(x: np.ndarray, P: np.ndarray, x_prior: np.ndarray, P_prior: np.ndarray, Phi: np.ndarray,
                 readout=None):
    """The RTS backward pass over one segment.

    Parameters
    ----------
    x, P : ndarray of shape (F, n), (F, n, n)
        Filtered (posterior) means and covariances.
    x_prior, P_prior : ndarray of shape (F, n), (F, n, n)
        Each frame's prior (entry 0 is not used).
    Phi : ndarray of shape (F, n, n)
        ``Phi[k]`` takes frame k-1's posterior to frame k's prior (entry 0 is not used).
    readout : callable(k, x_s, P_s), optional
        Called with each frame's smoothed mean and covariance (from the last frame back);
        without it the smoothed covariances are returned.

    Returns
    -------
    x_s : ndarray of shape (F, n)
    P_s : ndarray of shape (F, n, n) or None (with ``readout``)
    """
    F = x.shape[0]
    xs = x.copy()
    Ps_all = None if readout is not None else P.copy()
    Ps = P[F - 1].copy()
    if readout is not None:
        readout(F - 1, xs[F - 1], Ps)
    for k in range(F - 2, -1, -1):
        A = Phi[k + 1] @ P[k]                       # Phi P_k = (P_k Phi^T)^T
        Pp = 0.5 * (P_prior[k + 1] + P_prior[k + 1].T)
        try:
            Ct = linalg.cho_solve(linalg.cho_factor(Pp, check_finite=False), A, check_finite=False)
        except linalg.LinAlgError:
            Ct = np.linalg.lstsq(Pp, A, rcond=None)[0]
        C = Ct.T
        xs[k] = x[k] + C @ (xs[k + 1] - x_prior[k + 1])
        Ps = P[k] + C @ (Ps - Pp) @ Ct
        Ps = 0.5 * (Ps + Ps.T)
        if readout is not None:
            readout(k, xs[k], Ps)
        else:
            Ps_all[k] = Ps
    return xs, Ps_all


def smooth(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, *, max_bytes: int = MAX_BYTES,
           keep_alpha_cov: bool = False, should_stop=None, backend: str | None = None) -> Smoothed | None:
    """Smooth a run over the measured deflections of every marker (NaN where missing).

    ``keep_alpha_cov`` also keeps the smoothed covariance of the modal amplitudes;
    ``should_stop`` (checked every 64 frames, or between the compiled run's chunks) returning
    True abandons it (None is returned). ``backend`` as :class:`MembraneEstimator`'s: with numba
    (the default where it is installed) the forward pass is the compiled whole-run kernel, which
    keeps each frame's posterior covariance, its update's whitened gain and its transition's
    blocks, and the backward pass is compiled too (:func:`estimator.filter.kernel_rts.smooth_segment`,
    the same numbers through the adjoint recursion, with no inverse); the numpy path runs the
    filter frame by frame and RTS. Both give the same numbers (to round-off; the tests hold them
    equal to 1e-9).

    A ValueError when the method is ``setpoint`` (its excitation is not a state of the
    filter) or the smoother would need more than ``max_bytes`` of memory.
    """
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    F = t.size
    if config.method != "augmented":
        raise ValueError(_refusal(config, F, 0, max_bytes))
    if measured.shape != (F, config.n_markers):
        raise ValueError(f"measured has shape {measured.shape}, expected (F={F}, n_markers={config.n_markers})")
    est = MembraneEstimator(config, backend=backend)
    reason = _refusal(config, F, est.n_state, max_bytes, est)
    if reason is not None:
        raise ValueError(reason)
    return _filter_and_store(config, t, measured, (), keep_alpha_cov, should_stop, backend, max_bytes)[1]


def filter_and_smooth(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, *, horizons_s,
                      max_bytes: int = MAX_BYTES, log=print):
    """The filtered run (:func:`estimator.run.filter_run.run_filter`) and its smoothed run
    (:func:`smooth`) from one forward pass (the run keeps what the backward pass needs). Returns
    ``(run, smoothed)``, ``smoothed`` None with the reason logged where smoothing does not apply
    (the setpoint method, too long a run for memory)."""
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    est = MembraneEstimator(config)
    reason = _refusal(config, t.size, est.n_state, max_bytes, est)
    if reason is None and measured.shape == (t.size, config.n_markers):
        try:
            return _filter_and_store(config, t, measured, horizons_s, False, None, None, max_bytes)
        except StoreTooLarge as e:              # the numpy path's store (a fallback from the kernel)
            reason = str(e)
    if reason is not None:
        log(f"not smoothed: {reason}")
    return run_filter(config, t, measured, horizons_s=horizons_s), None


def _filter_and_store(config, t, measured, horizons_s, keep_alpha_cov: bool, should_stop, backend, max_bytes: int):
    """One forward run that keeps the smoother's quantities, then the backward pass per segment
    (compiled, or RTS on the numpy path's store). Returns ``(run, smoothed)``, or ``(None, None)``
    when ``should_stop`` stopped it; a ValueError where the numpy path (a transition without the
    kernel's block structure) would need more than ``max_bytes`` (:class:`StoreTooLarge`)."""
    store: dict = {"max_bytes": max_bytes}
    run = run_filter(config, t, measured, horizons_s=horizons_s, should_stop=should_stop, backend=backend,
                     store=store)
    if run is None:
        return None, None
    est = MembraneEstimator(config, backend="numpy" if store["kind"] == "numpy" else backend)
    if store["kind"] == "numpy":
        segment = _rts_segments(store["x"], store["P"], store["x_prior"], store["P_prior"], store["Phi"],
                                keep_alpha_cov)
    else:
        segment = _compiled_segments(run.states, store)
    return run, _backward(est, t, store["starts"], est.n_state, keep_alpha_cov, segment)


def _kept_bytes(n_frames: int, n_state: int, est: MembraneEstimator | None = None) -> int:
    """The memory the smoother keeps for ``n_frames`` frames of ``n_state`` states: the numpy
    path's three ``n x n`` matrices a frame, or with ``est`` on the compiled kernel what its
    forward run keeps (:func:`estimator.filter.compiled.run_compiled`: one triangle of the posterior
    covariance, the update's rows of at most every measurement, the frequency columns of ``D``)."""
    if est is None or est.backend != "numba":
        return 24 * n_frames * n_state * n_state
    n, m, nc = n_state, len(est.config.measurement), est.measurement_columns.size
    return 8 * n_frames * (n * (n + 1) // 2 + m * (n + nc + 1) + est.n_z * (est.n_freq + est.n_rate) + 3) + 8


def _refusal(config: MembraneConfig, n_frames: int, n_state: int, max_bytes: int,
             est: MembraneEstimator | None = None) -> str | None:
    """Why a run cannot be smoothed (the setpoint method; more memory than ``max_bytes``,
    :func:`_kept_bytes`), or None."""
    if config.method != "augmented":
        return "smoothing needs the augmented method (the setpoint method's excitation is not a state)"
    need = _kept_bytes(n_frames, n_state, est)
    if need > max_bytes:
        return (f"smoothing {n_frames} frames of {n_state} states needs {need / 1e9:.1f} GB (more than "
                f"{max_bytes / 1e9:.1f} GB): smooth shorter spans, or run without smoothing")
    return None


def _backward(est: MembraneEstimator, t, starts, n: int, keep_alpha_cov: bool, segment) -> Smoothed:
    """The backward pass over each segment (from each of ``starts`` to the next), with the
    read-out at the markers: ``segment(a, b, rows, cols, ri, xs, mean, std, acov)`` smooths
    frames ``a .. b - 1`` into the arrays (:func:`rts_backward` on the numpy path,
    :func:`estimator.filter.kernel_rts.smooth_segment` compiled)."""
    F = np.asarray(t).size
    segments = list(zip(starts, [*starts[1:], F]))
    rows = np.ascontiguousarray(est.H_markers)
    cols = np.ascontiguousarray(est.measurement_columns, dtype=np.int64)
    ri = np.ascontiguousarray(est.readout_index, dtype=np.int64)
    mean, std = np.empty((F, rows.shape[0])), np.empty((F, rows.shape[0]))
    xs = np.empty((F, n))
    acov = np.empty((F if keep_alpha_cov else 0, ri.size, ri.size))
    with one_blas_thread():
        for a, b in segments:
            segment(a, b, rows, cols, ri, xs, mean, std, acov)
    return Smoothed(t=np.asarray(t, float), mean_mm=mean, std_mm=std, states=xs, segments=segments,
                    alpha_cov=acov if keep_alpha_cov else None)


def _rts_segments(x, P, xp, Pp, Phi, keep_alpha_cov: bool):
    """The numpy path's segment smoother for :func:`_backward`, over the filtered ``x``, ``P``,
    the priors ``xp``, ``Pp`` and the transitions ``Phi`` the forward pass kept."""
    def segment(a, b, rows, cols, ri, xs, mean, std, acov):
        def readout(k, xk, Pk):
            mean[a + k] = rows @ xk[cols]
            std[a + k] = modal_std(rows, Pk[np.ix_(cols, cols)])
            if keep_alpha_cov:
                acov[a + k] = Pk[np.ix_(ri, ri)]

        xs[a:b] = rts_backward(x[a:b], P[a:b], xp[a:b], Pp[a:b], Phi[a:b], readout=readout)[0]
    return segment


def _compiled_segments(states, store: dict):
    """The compiled segment smoother for :func:`_backward`
    (:func:`estimator.filter.kernel_rts.smooth_segment`), over what a compiled forward run stored
    (:func:`estimator.filter.compiled.run_compiled`)."""
    ch = Workspace(1, 0, 1, 1).ch

    def segment(a, b, rows, cols, ri, xs, mean, std, acov):
        J = np.union1d(cols, ri).astype(np.int64)          # the states read out
        cpos, rpos = np.searchsorted(J, cols), np.searchsorted(J, ri)
        smooth_segment(states, store["P_post"], store["Bd"], store["C"], store["D"], store["tab"], store["Df"],
                       store["W"], store["Hb"], store["yb"], store["m"], store["off"], a, b, rows, cols, J, cpos, rpos,
                       xs, mean, std, acov, ch)
    return segment
