r"""Every matrix product of a native update, in fp32 (MKL sgemm_), bf16 (MKL
cblas_gemm_bf16bf16f32, AMX) and bf16 on the kernel's own AMX code (`amx_gemm` in
ira/_update.c, per-call packing included), at the shapes and transpositions ira/_update.c
calls them.

  python bench/bf16_gemm_probe.py [--task cheetah|humanoid] [--rounds 7]

MKL's through ctypes from PyTorch's own libtorch_cpu.so, the kernel's through ctypes into
its `upd_gemm_loop` (one call each: about the same per-call overhead), 1 thread,
interleaved rounds, median per product. Row-major C[M, N] = op(A) op(B) as in `mm()`.
"""

import argparse
import ctypes
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
from ira import native_update as nu  # noqa: E402
from tools import bench  # noqa: E402

LIB = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
SGEMM, BGEMM = LIB.sgemm_, LIB.cblas_gemm_bf16bf16f32
_i, _f, _p = ctypes.c_int, ctypes.c_float, ctypes.c_void_p
BGEMM.argtypes = [_i, _i, _i, _i, _i, _i, _f, _p, _i, _p, _i, _f, _p, _i]
BGEMM.restype = None
SGEMM.restype = None
B, H, K = 256, 256, 10
ROW, NT, T = 101, 111, 112
P = ctypes.c_void_p


def shapes(obs, act):
    """(label, ta, tb, M, N, K) per product of one IRA update (d = 1, RDE at pi(s))."""
    i = obs + act
    out = []
    for lab, rows in (("target actor", B), ("actor", B)):
        out += [(f"{lab} fwd1", 0, 1, rows, H, obs), (f"{lab} fwd2", 0, 1, rows, H, H),
                (f"{lab} fwd3", 0, 1, rows, act, H)]
    for lab, rows in (("target critic", B), ("critic 2B", 2 * B), ("Q1", B)):
        out += [(f"{lab} fwd1", 0, 0, rows, H, i), (f"{lab} fwd2", 0, 0, rows, H, H),
                (f"{lab} fwd3", 0, 0, rows, 1, H)]
    out += [("rank state part", 0, 0, B, H, obs), ("rank action part (chunk)", 0, 0, 250, H, act),
            ("rank fwd2 (chunk)", 0, 0, 250, H, H), ("rank fwd3 (chunk)", 0, 0, 250, 1, H)]
    rows = 2 * B
    out += [("critic dW3", 1, 0, H, 1, rows), ("critic dX3", 0, 1, rows, H, 1),
            ("critic dW2", 1, 0, H, H, rows), ("critic dX2", 0, 1, rows, H, H),
            ("critic dW1", 1, 0, i, H, rows),
            ("Q1 dX2", 0, 1, B, H, H), ("Q1 dX1", 0, 1, B, i, H),
            ("actor dW3", 1, 0, act, H, B), ("actor dX3", 0, 0, B, H, act),
            ("actor dW2", 1, 0, H, H, B), ("actor dX2", 0, 0, B, H, H),
            ("actor dW1", 1, 0, H, obs, B)]
    return out


def operands(ta, tb, m, n, k):
    a = torch.randn((k, m) if ta else (m, k))
    b = torch.randn((n, k) if tb else (k, n))
    return a, b, torch.zeros(m, n)


def call_f32(ta, tb, m, n, k, a, b, c):
    # column-major C^T = op(B)^T op(A)^T
    ca, cb = ctypes.c_char(b"T" if ta else b"N"), ctypes.c_char(b"T" if tb else b"N")
    lda, ldb = (m if ta else k), (k if tb else n)
    one, zero = ctypes.c_float(1.0), ctypes.c_float(0.0)
    ii = ctypes.c_int
    args = (ctypes.byref(cb), ctypes.byref(ca), ctypes.byref(ii(n)), ctypes.byref(ii(m)),
            ctypes.byref(ii(k)), ctypes.byref(one), P(b.data_ptr()), ctypes.byref(ii(ldb)),
            P(a.data_ptr()), ctypes.byref(ii(lda)), ctypes.byref(zero), P(c.data_ptr()),
            ctypes.byref(ii(n)))
    keep = (a, b, c)  # the call holds raw pointers: keep the tensors alive
    return lambda: SGEMM(*args) if keep else None


def call_bf16(ta, tb, m, n, k, a, b, c):
    lda, ldb = (m if ta else k), (k if tb else n)
    args = (ROW, T if ta else NT, T if tb else NT, m, n, k, ctypes.c_float(1.0),
            P(a.data_ptr()), lda, P(b.data_ptr()), ldb, ctypes.c_float(0.0),
            P(c.data_ptr()), n)
    keep = (a, b, c)
    return lambda: BGEMM(*args) if keep else None


def call_amx(nat, ta, tb, m, n, k, a, b, c):
    args = (ctypes.byref(nat.net), 1, ta, tb, m, n, k, a.data_ptr(), b.data_ptr(), nu._ptr(c), 1)
    keep = (a, b, c)
    return lambda: nat.lib.upd_gemm_loop(*args) if keep else None


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="cheetah")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--reps", type=int, default=50)
    a = p.parse_args()
    torch.set_num_threads(1)
    obs, act = {"cheetah": (17, 6), "humanoid": (67, 21)}[a.task]
    nat = bench.build("td3_d1_bf16", obs, act)[0]._native
    if not nat.net.amx:
        raise SystemExit("error: this CPU or kernel build has no AMX (amx_bf16, -march=native)")
    calls = []
    for lab, ta, tb, m, n, k in shapes(obs, act):
        x, y, c = operands(ta, tb, m, n, k)
        xb, yb = x.bfloat16(), y.bfloat16()
        c2, c3 = torch.zeros_like(c), torch.zeros_like(c)
        f32, bf = call_f32(ta, tb, m, n, k, x, y, c), call_bf16(ta, tb, m, n, k, xb, yb, c2)
        amx = call_amx(nat, ta, tb, m, n, k, xb, yb, c3)
        f32(), bf(), amx()
        ref = (x.T if ta else x).double() @ (y.T if tb else y).double()
        refb = (xb.double().T if ta else xb.double()) @ (yb.double().T if tb else yb.double())
        assert torch.allclose(c.double(), ref, rtol=1e-4, atol=1e-3), lab
        assert torch.allclose(c2.double(), refb, rtol=1e-4, atol=1e-3), lab
        assert torch.allclose(c3.double(), refb, rtol=1e-4, atol=1e-3), lab
        calls.append((lab, ta, tb, m, n, k, f32, bf, amx))
    t = {c[0]: ([], [], []) for c in calls}
    for _ in range(a.rounds):
        for lab, *_, f32, bf, amx in calls:
            for j, fn in enumerate((f32, bf, amx)):
                s = time.perf_counter()
                for _ in range(a.reps):
                    fn()
                t[lab][j].append((time.perf_counter() - s) / a.reps * 1e6)
    print(f"task {a.task}, 1 thread; us per call (median of {a.rounds} rounds of {a.reps})")
    print(f"{'product':26} {'ta tb':5} {'M x N x K':>16} {'fp32':>8} {'bf16':>8} {'ratio':>6} "
          f"{'GF/s f32':>8} {'GF/s bf':>8} {'amx':>8} {'bf/amx':>6} {'GF/s amx':>8}")
    total = [0.0, 0.0, 0.0]
    for lab, ta, tb, m, n, k, *_ in calls:
        f, b, x = (statistics.median(v) for v in t[lab])
        fl = 2 * m * n * k / 1e3
        total = [total[0] + f, total[1] + b, total[2] + x]
        print(f"{lab:26} {ta} {tb}   {f'{m}x{n}x{k}':>16} {f:8.1f} {b:8.1f} {f / b:6.2f} "
              f"{fl / f:8.1f} {fl / b:8.1f} {x:8.1f} {b / x:6.2f} {fl / x:8.1f}")
    print(f"{'sum':26} {'':5} {'':>16} {total[0]:8.1f} {total[1]:8.1f} "
          f"{total[0] / total[1]:6.2f} {'':>8} {'':>8} {total[2]:8.1f} {total[1] / total[2]:6.2f}")


if __name__ == "__main__":
    main()
