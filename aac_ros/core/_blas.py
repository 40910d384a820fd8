"""Low-level helpers for the numba sweep kernels: a BLAS ``dgemm`` with ``beta``, and
streaming stores.

numba's ``np.dot`` calls BLAS ``dgemm`` but always with ``beta = 0`` (it overwrites its output)
and only on whole contiguous arrays. The coupled Riccati kernel wants ``C += A'B`` straight into
a sub-block of P (no temporary and no extra pass), so it calls the same ``dgemm`` that numba
uses — SciPy's ``scipy.linalg.cython_blas`` — through its address. The address is a run-time
argument of the kernel, not a constant baked into the machine code, so the kernels stay
cacheable (``cache=True``) across processes.

``stream_f64`` stores with LLVM's ``!nontemporal`` hint (MOVNTI on x86-64): the 30-DOF sweep
writes 28 MB of gains once and never reads them again, and writing them through the caches
cost it about 10 % of its time. ``store_fence`` orders those stores before the kernel returns.

All functions here are numba intrinsics: call them only from ``@njit`` code. BLAS arguments are
Fortran-style pointers (``int`` / ``double`` / ``char`` passed by address; addresses are plain
integers, e.g. ``arr.ctypes.data``). A C-order array seen by Fortran is its transpose.
"""
from __future__ import annotations

from llvmlite import ir
from numba.core import types
from numba.extending import get_cython_function_address, intrinsic


def dgemm_address() -> int:
    """Address of SciPy's BLAS ``dgemm`` (Fortran interface, 32-bit integers)."""
    return get_cython_function_address("scipy.linalg.cython_blas", "dgemm")


def _call_codegen(context, builder, signature, args):
    i8p = ir.IntType(8).as_pointer()
    fnty = ir.FunctionType(ir.VoidType(), [i8p] * (len(args) - 1))
    fn = builder.inttoptr(args[0], fnty.as_pointer())
    builder.call(fn, [builder.inttoptr(a, i8p) for a in args[1:]])
    return context.get_dummy_value()


@intrinsic
def call_dgemm(typingctx, fptr, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):
    """``dgemm(transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)`` at address ``fptr``;
    every argument is the integer address of its value (Fortran calling convention)."""
    sig = types.void(fptr, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)
    return sig, _call_codegen


@intrinsic
def stream_f64(typingctx, addr, value):
    """Store the float64 ``value`` at integer address ``addr`` with a non-temporal hint."""
    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        store = builder.store(builder.bitcast(args[1], i64),
                              builder.inttoptr(args[0], i64.as_pointer()))
        store.set_metadata("nontemporal",
                           builder.module.add_metadata([ir.Constant(ir.IntType(32), 1)]))
        return context.get_dummy_value()
    return types.void(addr, value), codegen


@intrinsic
def store_fence(typingctx):
    """A sequentially consistent fence (orders the weakly ordered streaming stores)."""
    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()
    return types.void(), codegen


__all__ = ["dgemm_address", "call_dgemm", "stream_f64", "store_fence"]
