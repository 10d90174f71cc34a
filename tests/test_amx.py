"""The bf16 products on AMX tiles (`amx_gemm` in ira/_update.c) against exact math and
against MKL's bf16 GEMM, and the fallback to MKL where AMX is absent.

Bounds from the unit roundoffs alone (as tests/test_native_bf16.py): a K-long dot product
of float32 inputs rounded to bf16 (u = 2^-8) and accumulated in float32 (u32 = 2^-24) is
within gamma_K = (1 + u)^2 (1 + u32)^K - 1 of the exact one, relative to sum_i |a_i b_i|;
of inputs that are bf16 already, within (1 + u32)^K - 1 (each bf16 x bf16 product is exact
in float32; only the K additions round).
"""

import ctypes
import subprocess

import pytest
import torch

from ira import native
from ira import native_update as nu

from .test_native_bf16 import U32, U_BF16, batches, config, gamma, make_agent

D = torch.float64
pytestmark = pytest.mark.skipif(nu.bf16_unsupported() is not None or not nu.amx_available(),
                                reason="needs a CPU with AMX-BF16 (and MKL's bf16 GEMM)")

# (ta, tb, M, N, K): every shape and transposition the update makes at the cheetah and
# humanoid sizes (256-wide, batch 256, K = 10 neighbours: ranking chunks of 250 rows),
# traced by tools/bench.py, then odd sizes: K or N not a multiple of a tile (16 columns,
# 32 of K), 17 / 23 / 67 inputs, rows not a multiple of 16, 1-wide
SHAPES = [
    (0, 1, 256, 256, 256), (0, 1, 256, 6, 256), (0, 1, 256, 21, 256),  # actor forward
    (0, 0, 256, 256, 256), (0, 0, 512, 256, 256), (0, 0, 250, 256, 256),  # critic forward
    (0, 1, 512, 256, 256), (0, 1, 256, 256, 256),  # d loss / d input
    (1, 0, 256, 256, 512), (1, 0, 23, 256, 512), (1, 0, 88, 256, 512),  # critic dW
    (1, 0, 256, 256, 256), (1, 0, 256, 17, 256), (1, 0, 256, 67, 256),  # actor dW
    (1, 0, 6, 256, 256), (0, 0, 256, 256, 6),  # the action-wide ones
    (0, 0, 17, 23, 67), (0, 1, 23, 17, 67), (1, 0, 67, 23, 17), (1, 1, 17, 67, 23),
    (0, 0, 100, 21, 67), (0, 1, 33, 1, 5), (1, 1, 1, 1, 1), (0, 0, 250, 18, 256),
]


def operands(ta, tb, m, n, k, seed=0):
    """Random float32 A (stored [K, M] if ta) and B (stored [N, K] if tb)."""
    g = torch.Generator().manual_seed(seed + 7 * m + 11 * n + k)
    a = torch.randn(k, m, generator=g) if ta else torch.randn(m, k, generator=g)
    b = torch.randn(n, k, generator=g) if tb else torch.randn(k, n, generator=g)
    return a, b


def product(nat, amx, ta, tb, m, n, k, a, b, guard=64):
    """C = op(A) op(B) in bf16 through the kernel's BLAS call (upd_gemm_loop) on the AMX
    code (amx=1) or MKL (0); C [m, n] from a NaN-filled buffer whose `guard` floats past
    the end are returned too, to check nothing is written outside C."""
    out = torch.full((m * n + guard,), float("nan"))
    ha, hb = a.bfloat16(), b.bfloat16()  # held: the call reads them
    nat.net.amx = amx
    status = nat.lib.upd_gemm_loop(ctypes.byref(nat.net), 1, ta, tb, m, n, k, ha.data_ptr(),
                                   hb.data_ptr(), nu._ptr(out), 1)
    assert status == 0
    return out[:m * n].view(m, n), out[m * n:]


@pytest.fixture(scope="module")
def nat():
    return make_agent(config("td3"), 20, 3)._native


def test_the_update_uses_amx_where_the_cpu_has_it(nat):
    assert nat.net.amx == 1 and nat.lib.upd_amx_available() == 1


@pytest.mark.parametrize("ta,tb,m,n,k", SHAPES)
def test_each_amx_product_is_within_the_bf16_dot_product_bound(nat, ta, tb, m, n, k):
    a, b = operands(ta, tb, m, n, k)
    c, guard = product(nat, 1, ta, tb, m, n, k, a, b)
    assert torch.isnan(guard).all()  # nothing written past C
    opa, opb = (a.T if ta else a).to(D), (b.T if tb else b).to(D)
    # against the exact product of the float32 inputs: the bf16 rounding and the sums
    err = (c.to(D) - opa @ opb).abs()
    scale = opa.abs() @ opb.abs()
    assert (err <= gamma(k, U_BF16) * scale).all()
    if k > 1:
        assert (err > gamma(k, 0.0) * scale).any()  # it did round the inputs to bf16
    # against the exact product of the bf16-rounded inputs: only float32 accumulation
    ha, hb = opa.bfloat16().to(D), opb.bfloat16().to(D)
    exact = (c.to(D) - ha @ hb).abs()
    assert (exact <= ((1 + U32) ** k - 1) * (ha.abs() @ hb.abs())).all()


@pytest.mark.parametrize("ta,tb,m,n,k", SHAPES)
def test_amx_and_mkl_products_agree_to_float32_accumulation(nat, ta, tb, m, n, k):
    """The two bf16 paths differ at most in the order of the float32 additions (observed:
    the same bits at all these shapes; the bound allows any order)."""
    a, b = operands(ta, tb, m, n, k, seed=1)
    c_amx, _ = product(nat, 1, ta, tb, m, n, k, a, b)
    c_mkl, _ = product(nat, 0, ta, tb, m, n, k, a, b)
    ha = (a.T if ta else a).bfloat16().to(D).abs()
    hb = (b.T if tb else b).bfloat16().to(D).abs()
    bound = 2 * ((1 + U32) ** k - 1) * (ha @ hb)
    assert ((c_amx.to(D) - c_mkl.to(D)).abs() <= bound).all()


def _run(agent, data):
    for b in data:
        agent.update(b)
    return [f.clone() for f in agent._native._flats]


@pytest.mark.parametrize("algorithm,obs,act,batch,hidden", [
    ("td3", 17, 6, 50, (48, 40)),
    ("ira", 23, 5, 40, (64, 33)),
    ("ira", 67, 21, 64, (64, 64)),
])
def test_a_whole_update_on_amx_agrees_with_mkl(algorithm, obs, act, batch, hidden):
    """Same agent, same batches, the bf16 products on AMX or in MKL: the parameters after
    a few updates differ by far less than bf16 and fp32 do. MKL's bf16 GEMM is replaced by
    a no-op in the AMX run, so a product that did not run on AMX would leave its output
    unwritten and the runs apart."""
    def agent_with(amx=None, precision="bf16"):
        cfg = config(algorithm, precision, hidden, batch=batch, policy_delay=1)
        agent = make_agent(cfg, obs, act)
        if precision == "bf16":
            agent._native = nu.NativeUpdate(agent, "bf16", amx=amx)
        return agent

    data = batches(4, batch, obs, act)
    amx = agent_with(amx=True)
    amx._native.net.gemm_bf16 = ctypes.cast(amx._native.lib.upd_abi_version,
                                            ctypes.c_void_p).value
    runs = {"amx": _run(amx, data),
            "mkl": _run(agent_with(amx=False), data),
            "fp32": _run(agent_with(precision="fp32"), data)}
    for i in range(4):
        amx_vs_mkl = (runs["amx"][i] - runs["mkl"][i]).norm()
        bf16_vs_fp32 = (runs["mkl"][i] - runs["fp32"][i]).norm()
        assert bf16_vs_fp32 > 0
        assert amx_vs_mkl <= 1e-2 * bf16_vs_fp32


def test_without_amx_in_cpuinfo_the_mkl_path_runs_and_gives_its_numbers(tmp_path,
                                                                         monkeypatch):
    """A CPU with AVX512-BF16 but no AMX (simulated through $IRA_CPUINFO): the update picks
    MKL's bf16 GEMM, and its parameters are bit for bit those of amx=False's."""
    data = batches(3, 64, 20, 3)
    mkl = make_agent(config("ira"), 20, 3)
    mkl._native = nu.NativeUpdate(mkl, "bf16", amx=False)
    fake = tmp_path / "cpuinfo"
    fake.write_text("flags\t\t: fpu sse2 avx2 avx512f avx512_bf16\n")
    monkeypatch.setenv("IRA_CPUINFO", str(fake))
    assert not nu.amx_available()
    plain = make_agent(config("ira"), 20, 3)
    assert plain._native.net.amx == 0
    with pytest.raises(native.NativeBuildError, match="amx=True"):
        nu.NativeUpdate(plain, "bf16", amx=True)
    for a, b in zip(_run(plain, data), _run(mkl, data)):
        assert torch.equal(a, b)


def test_a_portable_build_compiles_without_amx_and_says_so(tmp_path):
    """Without -march=native the AMX code is left out: upd_amx_available() is 0, so the
    bf16 products go to MKL."""
    out = tmp_path / "upd.so"
    subprocess.run(["gcc", *native.BASE_FLAGS, "-shared", "-fPIC", str(nu._SOURCE), "-o",
                    str(out), "-lm"], check=True, capture_output=True)
    lib = ctypes.CDLL(str(out))
    assert lib.upd_abi_version() == nu._ABI
    assert lib.upd_amx_available() == 0
