"""Estimator benchmark: speed against filterpy, and setpoint vs augmented accuracy.

    python benchmarks/estimator_speed.py [--seconds 20] [--repeat 3]

1. Per-frame ``estimate`` + ``update`` of the paper configuration (M = N = 3, 30 measurement
   markers of 40, about half visible per frame, 72 fps), against filterpy's ``KalmanFilter``
   doing the same arithmetic (predict with the same Phi, Q; update with the visible rows),
   BLAS pinned to one thread, with the largest difference of the posteriors: the numpy path,
   the compiled kernel through the per-frame API, and the whole-run path (one compiled call,
   with the prior and posterior mean and std at every marker and three horizons ahead); the
   kernel's flop count per frame and the rate it reaches against one core's dgemm rate.
2. The one-frame-ahead error at the 10 held-out markers of both excitation methods on a
   synthetic run whose truth is independent of the estimator's collocation model: the
   steady-state Galerkin modal series (12 axisymmetric modes) of a uniformly loaded membrane
   driven by a heart-like periodic pressure (steep rise, slow relaxation).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.special import j1

from common.threads import one_blas_thread
from estimator import MembraneEstimator, ModalBasis, choose_measurement_markers, preset, run_filter


def heart_pressure(n_harmonics: int = 8):
    """Fourier coefficients of a heart-like pressure pulse (steep rise, slower relaxation)."""
    s = np.linspace(0, 1, 4096, endpoint=False)
    pulse = np.where(s < 0.15, np.sin(np.pi * s / 0.3) ** 2, np.exp(-((s - 0.15) / 0.22)))
    pulse = 10.0 * pulse
    spec = np.fft.rfft(pulse) / s.size
    c = spec[0].real
    a = 2 * spec[1 : n_harmonics + 1].real
    b = -2 * spec[1 : n_harmonics + 1].imag
    return c, a, b


def synthetic_truth(cfg, t, r, phi):
    """Deflection (T, P) of a uniformly loaded membrane: Galerkin modal series in closed form."""
    basis = ModalBasis(12, 0, cfg.radius_mm)
    c_mn = basis.k * cfg.radius_mm
    b = 2.0 / (c_mn * j1(c_mn))  # projection of 1 onto J0(k r) over the disk
    psi = basis.values(r, phi)
    c0, a, bb = heart_pressure()
    alpha = np.tile(c0 * b / (cfg.mu * basis.k**2), (t.size, 1))
    for j, (aj, bj) in enumerate(zip(a, bb), start=1):
        w = j * cfg.omega
        H = b / (cfg.mu * basis.k**2 - cfg.rho * w**2 + 1j * cfg.d * w)
        alpha += np.real((aj - 1j * bj) * np.exp(1j * w * t)[:, None] * H[None, :])
    return alpha @ psi.T


def scenario(seconds: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 40
    r = 60 * np.sqrt(rng.uniform(0.01, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    meas = choose_measurement_markers(n, 30, seed)
    cfg = preset("paper", marker_r_mm=r, marker_phi=phi, measurement=meas)
    t = np.arange(0, seconds, 1 / 72)
    truth = synthetic_truth(cfg, t, r, phi)
    y = truth[:, list(meas)] + rng.normal(0, cfg.sigma_v_mm, (t.size, 30))
    mask = rng.uniform(size=(t.size, 30)) < 0.5
    return cfg, t, truth, y, mask


def run_ours(cfg, t, y, mask, backend=None, one_call=False):
    """The per-frame API, ``estimate`` (the prior at every marker) + ``update``, or with
    ``one_call`` ``step`` (both in one call: the same numbers)."""
    est = MembraneEstimator(cfg, backend=backend)
    priors = np.empty((t.size, cfg.n_markers))
    posts = np.empty((t.size, est.P.shape[0]))
    with one_blas_thread():
        t0 = time.perf_counter()
        for k in range(t.size):
            if one_call:
                priors[k], _ = est.step(y[k], mask[k], t[k])
            else:
                priors[k] = est.estimate(t[k])
                est.update(y[k], mask[k], t[k])
            posts[k] = est.x[: est.P.shape[0]]
        elapsed = time.perf_counter() - t0
    return elapsed / t.size, priors, posts, est


def run_whole(cfg, t, y, mask):
    """The whole-run path (one compiled call): prior mean and std at every marker, update,
    posterior mean and std, per frame; the time of the frame loop alone (see the second figure)."""
    measured = np.full((t.size, cfg.n_markers), np.nan)
    measured[:, list(cfg.measurement)] = np.where(mask, y, np.nan)
    t0 = time.perf_counter()
    run = run_filter(cfg, t, measured, horizons_s=(0.05, 0.1, 0.2))
    return (time.perf_counter() - t0) / t.size, run


def run_filterpy(cfg, t, y, mask, est_ref):
    """filterpy on the same model, for the augmented method (no external input needed)."""
    est = MembraneEstimator(cfg, backend="numpy")
    nf = est.P.shape[0]
    kf = KalmanFilter(dim_x=nf, dim_z=y.shape[1])
    kf.x, kf.P = est.x[:nf].reshape(-1, 1).copy(), est.P.copy()
    Phi, Q = est.dynamics.discretize(t[1] - t[0])
    H = np.hstack([est.H, np.zeros((est.H.shape[0], nf - est.n_ef))])
    R = cfg.sigma_v_mm**2 * np.eye(y.shape[1])
    posts = np.empty((t.size, nf))
    with one_blas_thread():
        t0 = time.perf_counter()
        for k in range(t.size):
            if k:
                Phi, Q = est.dynamics.discretize(t[k] - t[k - 1])  # cached, as in ours
                kf.predict(F=Phi, Q=Q)
            _ = H @ kf.x  # the prior at the markers, as estimate() returns it
            m = mask[k]
            if m.any():
                kf.update(y[k, m].reshape(-1, 1), R=R[np.ix_(m, m)], H=H[m])
            posts[k] = kf.x.ravel()
        elapsed = time.perf_counter() - t0
    return elapsed / t.size, posts


def run_smoothers(cfg, t, y, mask, repeat: int):
    """The RTS smoother over the whole run, per frame: filterpy's ``batch_filter`` +
    ``rts_smoother`` (dense, every frame's covariance kept), this project's numpy smoother (frame
    by frame filter, scipy solves) and the compiled one (the whole-run kernel keeps what the
    backward pass needs; :func:`estimator.run.smoother.filter_and_smooth` returns the filtered run
    too). Returns per-frame seconds and the largest difference of the smoothed means."""
    from estimator.run.smoother import filter_and_smooth, smooth

    est = MembraneEstimator(cfg, backend="numpy")
    meas = list(cfg.measurement)
    measured = np.full((t.size, cfg.n_markers), np.nan)
    measured[:, meas] = np.where(mask, y, np.nan)
    nf = est.n_state
    Phi, Q = est.dynamics.discretize(t[1] - t[0])
    H = np.zeros((len(meas), nf))
    H[:, est.measurement_columns] = est.H
    kf = KalmanFilter(dim_x=nf, dim_z=len(meas))
    R = cfg.sigma_v_mm**2 * np.eye(len(meas))

    def filterpy_rts():
        kf.x, kf.P = est.x.reshape(-1, 1).copy(), est.P.copy()
        mus, covs = np.empty((t.size, nf)), np.empty((t.size, nf, nf))
        for k in range(t.size):          # batch_filter has no per-frame mask: the same loop, kept
            if k:
                kf.predict(F=Phi, Q=Q)
            m = mask[k]
            if m.any():
                kf.update(y[k, m].reshape(-1, 1), R=R[np.ix_(m, m)], H=H[m])
            mus[k], covs[k] = kf.x.ravel(), kf.P
        Fs, Qs = [np.eye(nf)] + [Phi] * (t.size - 1), [np.zeros((nf, nf))] + [Q] * (t.size - 1)
        return kf.rts_smoother(mus, covs, Fs, Qs)[0]

    out = {}
    with one_blas_thread():
        for name, fn in (("filterpy", filterpy_rts),
                         ("numpy", lambda: smooth(cfg, t, measured, backend="numpy").states),
                         ("compiled", lambda: smooth(cfg, t, measured, backend="numba").states),
                         ("filter and smoother, one pass", lambda: filter_and_smooth(
                             cfg, t, measured, horizons_s=(0.05, 0.1, 0.2), log=lambda *a: None)[1].states)):
            best, xs = np.inf, None
            for _ in range(repeat):
                t0 = time.perf_counter()
                xs = fn()
                best = min(best, time.perf_counter() - t0)
            out[name] = (best / t.size, xs)
    return out


def run_defaults(seconds: float, repeat: int) -> dict:
    """The frame loop as ``membrane run TRACKS`` runs it, on ``seconds`` of the synthetic run
    (its 20 s repeated): the defaults (tracked frequency, the smoother: one forward pass that
    keeps what the backward pass needs, then the backward pass), without the smoother, and
    without it at a fixed frequency; the best of ``repeat``, per frame, and the marginal cost
    per frame against a 20 s run (what a longer recording adds: no start-up, no acquisition)."""
    from estimator import run_filter
    from estimator.run.smoother import filter_and_smooth

    cfg0, t0, _, y0, mask0 = scenario(20.0)
    k = max(round(seconds / 20.0), 1)
    dt = t0[1] - t0[0]
    t = np.concatenate([t0 + i * (t0[-1] + dt) for i in range(k)])
    cfg = cfg0.replace(method="augmented", frequency="track", frame_states=True, acquire_s=6.0)
    out = {}
    for name, c, smooth in (("defaults: smoother on, frequency tracked", cfg, True),
                            ("--smooth off", cfg, False),
                            ("--smooth off --frequency fixed", cfg.replace(frequency="fixed", acquire_s=None), False)):
        per = []
        for tt, yy, mm in ((t0, y0, mask0), (t, np.tile(y0, (k, 1)), np.tile(mask0, (k, 1)))):
            measured = np.full((tt.size, c.n_markers), np.nan)
            measured[:, list(c.measurement)] = np.where(mm, yy, np.nan)
            best = np.inf
            for _ in range(repeat):
                s0 = time.perf_counter()
                if smooth:
                    filter_and_smooth(c, tt, measured, horizons_s=(0.1, 0.5), log=lambda *a: None)
                else:
                    run_filter(c, tt, measured, horizons_s=(0.1, 0.5))
                best = min(best, time.perf_counter() - s0)
            per.append(best)
        out[name] = (per[1] / t.size, (per[1] - per[0]) / (t.size - t0.size) if k > 1 else np.nan, per[1])
    return out, t.size


def blas_name() -> str:
    """The BLAS numpy and scipy call (threadpoolctl's report)."""
    from threadpoolctl import threadpool_info

    libs = {f"{i.get('internal_api')} {i.get('version')}" for i in threadpool_info() if i.get("user_api") == "blas"}
    return ", ".join(sorted(libs)) or "unknown"


def one_core_peak_gflops() -> float:
    """One core's attainable rate: a 1000 x 1000 dgemm with BLAS pinned to one thread."""
    a = np.random.default_rng(0).normal(size=(1000, 1000))
    with one_blas_thread():
        a @ a
        t0 = time.perf_counter()
        for _ in range(5):
            a @ a
        return 2e9 * 5 / (time.perf_counter() - t0) / 1e9


def kernel_flops(cfg, m: float) -> float:
    """Floating-point operations of one frame of the whole-run kernel (estimator/kernel.py)."""
    ne = cfg.n_ef
    nb, n = 2 * ne, 2 * ne + cfg.n_te * (2 * cfg.n_tp + 1)
    ng, K = n - nb, cfg.n_markers
    predict = 16 * ne * ne + 2 * 2 * nb * ng * ng + 2 * nb * nb * ng + 4 * ng**3 + 4 * nb * ng
    update = 2 * n * ne * m + m * m * ne + m**3 / 3 + n * m * m + n * n * m
    readout = 2 * (2 * K * ne * ne + 2 * K * ne)
    return predict + update + readout
def accuracy(cfg, t, truth, y, mask, warmup_s=5.0):
    held = np.setdiff1d(np.arange(cfg.n_markers), cfg.measurement)
    _, priors, _, _ = run_ours(cfg, t, y, mask)
    late = t >= warmup_s
    err = np.abs(priors[late][:, held] - truth[late][:, held])
    return err.mean(), err.max(), np.sqrt((err**2).mean())


def main(seconds: float = 20.0, repeat: int = 5) -> None:
    cfg, t, truth, y, mask = scenario(seconds)
    m = mask.mean() * 30
    print(f"{os.cpu_count()} cores; BLAS: {blas_name()}")
    print(f"paper configuration: N_EF = {cfg.n_ef}, N_CP = {cfg.n_cp}, {cfg.n_markers} markers, "
          f"{t.size} frames at 72 fps, {m:.1f} of 30 measurements per frame")
    print(f"truth amplitude: {np.abs(truth).max():.1f} mm peak, {truth.std():.1f} mm rms")
    print(f"\n== speed per frame (BLAS pinned to 1 thread; the best of {repeat} runs) ==")
    c = cfg.replace(method="augmented")
    fp, post_fp = min((run_filterpy(c, t, y, mask, None) for _ in range(repeat)), key=lambda r: r[0])
    rows = {}
    for backend in ("numpy", "numba"):
        best = min((run_ours(c, t, y, mask, backend) for _ in range(repeat)), key=lambda r: r[0])
        rows[backend] = best
    rows["step"] = min((run_ours(c, t, y, mask, one_call=True) for _ in range(repeat)), key=lambda r: r[0])
    whole = min((run_whole(c, t, y, mask) for _ in range(repeat)), key=lambda r: r[0])
    diff = lambda post: np.abs(post - post_fp).max() / np.abs(post_fp).max()  # noqa: E731
    print(f"  filterpy KalmanFilter, dense (predict, H x, update):       {fp * 1e6:7.1f} us")
    print(f"  numpy path, estimate + update:                             {rows['numpy'][0] * 1e6:7.1f} us  "
          f"({fp / rows['numpy'][0]:4.1f}x filterpy; posteriors {diff(rows['numpy'][2]):.1e} from filterpy's)")
    print(f"  compiled kernel, estimate + update (the per-frame API):    {rows['numba'][0] * 1e6:7.1f} us  "
          f"({fp / rows['numba'][0]:4.1f}x filterpy; posteriors {diff(rows['numba'][2]):.1e} from filterpy's)")
    print(f"  compiled kernel, step (estimate + update in one call):     {rows['step'][0] * 1e6:7.1f} us  "
          f"({fp / rows['step'][0]:4.1f}x filterpy, target 7x; posteriors {diff(rows['step'][2]):.1e} from "
          f"filterpy's; priors {np.abs(rows['step'][1] - rows['numba'][1]).max():.1e} from estimate's)")
    post_whole = whole[1].states
    print(f"  compiled kernel, whole run with prior and posterior mean+std at all 40 markers, per frame, "
          f"setup and predictions ahead included: {whole[0] * 1e6:7.1f} us  ({fp / whole[0]:4.1f}x filterpy; "
          f"posteriors {diff(post_whole):.1e})")
    print(f"  whole {seconds:g} s run over {t.size} frames with results (3 horizons): {whole[0] * t.size * 1e3:6.1f} ms "
          f"(target 30 ms)")
    setpoint = min(run_ours(cfg.replace(method="setpoint"), t, y, mask)[0] for _ in range(repeat))
    print(f"  setpoint method, compiled steps, estimate + update:        {setpoint * 1e6:7.1f} us")
    flops = kernel_flops(c, m)
    peak = one_core_peak_gflops()
    rate = flops / whole[0] / 1e9
    print(f"  kernel work: {flops / 1e3:.0f} kflop per frame; {rate:.1f} GFLOP/s over the whole run, "
          f"{100 * rate / peak:.0f}% of one core's {peak:.0f} GFLOP/s (a 1000 x 1000 dgemm)")
    print(f"\n== RTS smoother over the whole run, per frame (the best of {min(repeat, 3)} runs) ==")
    sm = run_smoothers(c, t, y, mask, min(repeat, 3))
    ref = sm["filterpy"][1]
    for name, (sec, xs) in sm.items():
        d = np.abs(xs - ref).max() / np.abs(ref).max()
        print(f"  {name:30s} {sec * 1e6:7.1f} us  ({sm['filterpy'][0] / sec:4.1f}x filterpy; smoothed means {d:.1e} "
              "from filterpy's)")
    defaults, n_frames = run_defaults(160.0, min(repeat, 3))
    print(f"\n== the frame loop of membrane run TRACKS, {n_frames} frames (160 s), per frame (the best of "
          f"{min(repeat, 3)} runs; marginal: against 20 s) ==")
    for name, (per, marginal, total) in defaults.items():
        print(f"  {name:42s} {per * 1e6:7.1f} us ({total:.2f} s), marginal {marginal * 1e6:7.1f} us"
              + ("  (target 50 us)" if name.startswith("defaults") else ""))
    print("\n== one-frame-ahead error at the 10 held-out markers (after 5 s), mm ==")
    print(f"  {'method':9s} {'sigma_w':>7s} {'sigma_th':>8s}  {'mean':>6s} {'max':>6s} {'rms':>6s}")
    for method in ("augmented", "setpoint"):
        for sw in (0.5, 2.0, 5.0):
            for st in (0.5, 2.0):
                m, mx, rms = accuracy(cfg.replace(method=method, sigma_w=sw, sigma_theta=st), t, truth, y, mask)
                print(f"  {method:9s} {sw:7.1f} {st:8.1f}  {m:6.3f} {mx:6.3f} {rms:6.3f}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args()
    main(a.seconds, a.repeat)
