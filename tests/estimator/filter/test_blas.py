"""scipy's BLAS/LAPACK bound for compiled code (estimator/blas.py), called on row-major arrays as
the kernel calls them, against numpy's products and Cholesky factor."""

import numpy as np
import pytest

from estimator.filter import kernel

pytestmark = pytest.mark.skipif(not kernel.HAVE_NUMBA, reason="numba is not installed: nothing is bound")


def _work():
    return np.frombuffer(b"NTLUR", np.uint8).copy(), np.empty(8, np.int32), np.empty(4)


def test_gemm_gemv_syrk_potrf_against_numpy():
    from estimator.filter.blas import CH_L, CH_N, CH_T, gemm, gemv, potrf, syrk

    ch, iw, dw = _work()
    rng = np.random.default_rng(0)
    p, r, q = 5, 7, 4
    X, Y = rng.normal(size=(p, r)), rng.normal(size=(r, q))
    C = np.zeros((p, q))
    # row-major C = X Y is column-major C^T = Y^T X^T: M = q, N = p, K = r
    gemm(ch, CH_N, CH_N, q, p, r, 1.0, Y, q, X, r, 0.0, C, q, iw, dw)
    np.testing.assert_allclose(C, X @ Y, rtol=1e-13, atol=1e-13)
    C2 = rng.normal(size=(p, q))
    expect = 2.0 * X @ Y + 0.5 * C2
    gemm(ch, CH_N, CH_N, q, p, r, 2.0, Y, q, X, r, 0.5, C2, q, iw, dw)
    np.testing.assert_allclose(C2, expect, rtol=1e-13, atol=1e-13)
    # y := A x + y with row-major A (m x n) is column-major A^T: gemv with 'T'... as the kernel does with 'N' on Wt
    W = rng.normal(size=(3, 6))                                # row-major (m x nf) = column-major (nf x m)
    v, y = rng.normal(size=3), rng.normal(size=6)
    expect = W.T @ v + y
    gemv(ch, CH_N, 6, 3, 1.0, W, 6, v, 1.0, y, iw, dw)
    np.testing.assert_allclose(y, expect, rtol=1e-13, atol=1e-13)
    # P := P - W^T W on the column-major lower triangle (row-major upper), as the update does
    P = np.eye(6) * 10.0
    syrk(ch, CH_L, CH_N, 6, 3, -1.0, W, 6, 1.0, P, 6, iw, dw)
    full = np.eye(6) * 10.0 - W.T @ W
    np.testing.assert_allclose(np.triu(P), np.triu(full), rtol=1e-13, atol=1e-13)
    # Cholesky of an SPD matrix: column-major lower L is row-major upper L^T
    A = rng.normal(size=(5, 5))
    S = A @ A.T + 5 * np.eye(5)
    F = S.copy()
    assert potrf(ch, CH_L, 5, F, 5, iw) == 0
    np.testing.assert_allclose(np.triu(F).T, np.linalg.cholesky(S), rtol=1e-12, atol=1e-12)
    assert potrf(ch, CH_L, 2, -np.eye(2), 2, iw) > 0               # not positive definite: LAPACK's info
    assert CH_T == 1
