"""scipy's BLAS and LAPACK as external functions of compiled (numba) code: ``dgemm``, ``dsyrk``,
``dgemv``, ``dpotrf`` (through ``scipy.linalg.cython_blas`` and
``cython_lapack``), each registered as a symbol at import so that the compiled functions of
:mod:`estimator.filter.kernel` can be cached on disk, and wrapped for row-major arrays."""

from __future__ import annotations

import llvmlite.binding as _llvm
from numba import njit
from numba import types as _types
from numba.extending import get_cython_function_address

__all__ = ["CH_N", "CH_T", "CH_L", "CH_U", "CH_R", "gemm", "syrk", "gemv", "potrf"]

CH_N, CH_T, CH_L, CH_U, CH_R = 0, 1, 2, 3, 4   # indices into the characters array (kernel.Workspace.ch)


def _fn(lib: str, name: str, n_args: int):
    """A BLAS/LAPACK routine of scipy as an external symbol of the compiled code (so that
    the compiled functions can be cached on disk: the symbol is registered at import)."""
    symbol = f"membrane_motion_{name}"
    _llvm.add_symbol(symbol, get_cython_function_address(lib, name))
    return _types.ExternalFunction(symbol, _types.void(*([_types.voidptr] * n_args)))


_dgemm = _fn("scipy.linalg.cython_blas", "dgemm", 13)
_dsyrk = _fn("scipy.linalg.cython_blas", "dsyrk", 10)
_dgemv = _fn("scipy.linalg.cython_blas", "dgemv", 11)
_dpotrf = _fn("scipy.linalg.cython_lapack", "dpotrf", 5)


# Column-major BLAS on row-major arrays: a row-major (r x c) array is the column-major
# (c x r) matrix, its transpose. Each wrapper takes the characters (ch), ints (iw) and
# scalars (dw) through small work arrays, since BLAS takes every argument by pointer.
@njit(cache=True)
def gemm(ch, ta, tb, M, N, K, alpha, A, lda, B, ldb, beta, C, ldc, iw, dw):  # pragma: no cover
    iw[0], iw[1], iw[2], iw[3], iw[4], iw[5] = M, N, K, lda, ldb, ldc
    dw[0], dw[1] = alpha, beta
    _dgemm(ch[ta:].ctypes, ch[tb:].ctypes, iw[0:].ctypes, iw[1:].ctypes, iw[2:].ctypes, dw[0:].ctypes, A.ctypes,
           iw[3:].ctypes, B.ctypes, iw[4:].ctypes, dw[1:].ctypes, C.ctypes, iw[5:].ctypes)


@njit(cache=True)
def syrk(ch, uplo, trans, N, K, alpha, A, lda, beta, C, ldc, iw, dw):  # pragma: no cover
    iw[0], iw[1], iw[2], iw[3] = N, K, lda, ldc
    dw[0], dw[1] = alpha, beta
    _dsyrk(ch[uplo:].ctypes, ch[trans:].ctypes, iw[0:].ctypes, iw[1:].ctypes, dw[0:].ctypes, A.ctypes,
           iw[2:].ctypes, dw[1:].ctypes, C.ctypes, iw[3:].ctypes)


@njit(cache=True)
def gemv(ch, trans, M, N, alpha, A, lda, x, beta, y, iw, dw):  # pragma: no cover
    iw[0], iw[1], iw[2], iw[3] = M, N, lda, 1
    dw[0], dw[1] = alpha, beta
    _dgemv(ch[trans:].ctypes, iw[0:].ctypes, iw[1:].ctypes, dw[0:].ctypes, A.ctypes, iw[2:].ctypes, x.ctypes,
           iw[3:].ctypes, dw[1:].ctypes, y.ctypes, iw[3:].ctypes)


@njit(cache=True)
def potrf(ch, uplo, N, A, lda, iw):  # pragma: no cover
    iw[0], iw[1], iw[2] = N, lda, 0
    _dpotrf(ch[uplo:].ctypes, iw[0:].ctypes, A.ctypes, iw[1:].ctypes, iw[2:].ctypes)
    return iw[2]
