"""`agent.backend = "native"`: the learner's update as native calls into ira/_update.c.

`Agent.update` with the torch backend is the reference; this is the same update (target
policy smoothing, clipped double-Q target, squared TD error, Q1's policy gradient, Adam,
Polyak; for IRA and NNTD3 also the neighbour ranking, RDE and GAG) with hand-written
backward passes and the elementwise work fused into a few loops around the BLAS `sgemm_`
that PyTorch calls, so that an update costs little more than its matrix products
(bench/README.md). The retrieval itself stays in Python (`KNNIndex`, whose search is native
already); a guided update is `policy()` -> search -> `update()`.

It works in place on the Agent's own tensors (flat parameters, Adam moments, step
counts), so checkpoints, evaluation and metrics do not know which backend ran them; the
target-policy noise is still drawn by the Agent's generator. Results agree with the torch
backend to float rounding, not bit for bit (tests/test_native_update.py).

`agent.precision = "bf16"` runs the wide matrix products in bf16 with fp32 accumulation
(on the CPU's AMX tiles through the kernel's own code where the CPU lists amx_bf16 and the
kernel was built for it, `amx_available()`; else MKL's cblas_gemm_bf16bf16f32 from the same
libtorch_cpu, with the same results up to the order of the fp32 additions); the
master weights, Adam, Polyak, losses, TD targets and the ranking's comparisons stay fp32
(ira/_update.c says which products and why; bench/README.md has the speed and the
evidence that it learns the same). The kernel keeps bf16 shadows of the four parameter
vectors current as it writes them; when the parameters were changed from outside (a
checkpoint load: any in-place torch write bumps the tensors' version counters) they are
rebuilt before the next call. A CPU without bf16 matrix instructions is refused
(`bf16_unsupported`) unless `emulate=True` (`agent.bf16_emulate`): then MKL's bf16 GEMM runs
its generic code, which rounds the inputs to bf16 and accumulates in fp32 as the hardware
does, at about the fp32 speed: bf16's numerics on any CPU, for studies and tests.

SAC (`SACAgent`, ira/sac.py) runs through `update_sac` (the kernel's `upd_sac_update`): the
Gaussian draws come from the agent's generator, the temperature step is done in the kernel
too, and the same tensors (flat parameters, the three Adam states, log alpha) are updated in
place, so SAC's checkpoints do not know the backend either (tests/test_native_sac.py).

Only for what the kernel implements: the CPU; TD3, DDPG, IRA (RDE or no representation
term), IRA on DDPG, NNTD3, PEER (its feature term as RDE_PEER), ALH's TD3 part, SAC and
MBPO's SAC; MLPs with 1 to 7 hidden layers. InfoNCE (IRA(CL)) is the one term it refuses, at
start-up (configlib, `unsupported`), never run on the other backend silently.

The seam: `_Net` and `_Call` mirror the kernel's `upd_net` and `upd_call` with ctypes, and
the switch codes (RDE_*, GAG_SCALE_*), the metric slots (M_*) and the parts (PART_*) are
named on both sides; `_check_seam` compares the structs' sizes, every field's offset and
every constant with what the kernel reports (`upd_seam_*`) when it is loaded, so a stale or
mismatched kernel is a one-line error, never a crash or a silently wrong update.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ira import native

if TYPE_CHECKING:
    import torch  # imported where used: settling a config asks this module without torch

_SOURCE = Path(__file__).with_name("_update.c")
_ABI = 8  # must match UPD_ABI in _update.c
_MAXL = 8
MAX_LAYERS = _MAXL  # linear layers per network (hidden layers + 1)
# metrics vector slots; M_QW, M_GAGW: the weights of the actor step's Q and GAG terms;
# M_ALPHA, M_TEMPERATURE, M_ENTROPY (SAC): alpha at the update's start, Eq. 18's loss,
# -mean_b log pi(a|s)
(M_CRITIC, M_TD, M_Q1, M_Q2, M_Y, M_ACTOR, M_RDE, M_GAG, M_QW, M_GAGW, M_ALPHA,
 M_TEMPERATURE, M_ENTROPY) = range(13)
M_COUNT = 13
# upd_call.rde: the critic's representation term; upd_call.gag_scale: ira.gag_scale's codes
RDE_NONE, RDE_POLICY, RDE_REPLAY, RDE_PEER = range(4)
GAG_SCALE = {"none": 0, "q": 1, "grad": 2}
# The parts of an update (PART_* in _update.c) that NativeUpdate(fp32_parts=...) can keep in
# fp32 in bf16 precision, and the default: the actor step's forward path, pi(s) and
# Q1(s, pi(s)), which the policy gradient dQ1/da (a small difference of large terms) is
# taken at: in bf16 the actor gradient's cosine to fp32's is 0.990-0.995 on trained
# checkpoints, with these two in fp32 0.9999; Q1's backward to pi and everything else may
# be bf16 (bench/bf16_equivalence.log).
PARTS = {"target": 1, "rank": 2, "critic_fwd": 4, "critic_bwd": 8, "q1": 16, "q1_bwd": 128,
         "actor_bwd": 32, "policy": 64}
DEFAULT_FP32_PARTS = ("policy", "q1")


def parse_parts(text: str) -> tuple[str, ...]:
    """`agent.bf16_fp32_parts`, names from PARTS joined by "+" ("" for none), as a tuple;
    ValueError, naming the choices, for an unknown or repeated name."""
    names = tuple(n.strip() for n in text.split("+")) if text.strip() else ()
    bad = [n for n in names if n not in PARTS]
    if bad or len(set(names)) != len(names):
        raise ValueError(f"agent.bf16_fp32_parts={text!r}: each of its '+'-joined names must "
                         f"be one of {', '.join(PARTS)}, once (e.g. 'policy+q1', the default)")
    return names

_P = ctypes.POINTER(ctypes.c_float)
_ARR = _P * _MAXL
_I32, _F32 = ctypes.c_int32, ctypes.c_float


class _Net(ctypes.Structure):
    """Mirror of `upd_net` in _update.c."""

    _fields_ = [
        ("batch", _I32), ("members", _I32), ("layers", _I32), ("max_k", _I32),
        ("asz", _I32 * (_MAXL + 1)), ("csz", _I32 * (_MAXL + 1)),
        ("aw", _ARR), ("ab", _ARR), ("atw", _ARR), ("atb", _ARR), ("agw", _ARR), ("agb", _ARR),
        ("cw", _ARR), ("cb", _ARR), ("ctw", _ARR), ("ctb", _ARR), ("cgw", _ARR), ("cgb", _ARR),
        ("a_flat", _P), ("at_flat", _P), ("ag_flat", _P), ("a_m", _P), ("a_v", _P),
        ("c_flat", _P), ("ct_flat", _P), ("cg_flat", _P), ("c_m", _P), ("c_v", _P),
        ("a_n", ctypes.c_int64), ("c_n", ctypes.c_int64),
        ("scratch", _P), ("sgemm", ctypes.c_void_p),
        ("bf16", _I32), ("gemm_bf16", ctypes.c_void_p),
        ("a_flat_h", ctypes.c_void_p), ("at_flat_h", ctypes.c_void_p),
        ("c_flat_h", ctypes.c_void_p), ("ct_flat_h", ctypes.c_void_p),
        ("scratch_h", ctypes.c_void_p), ("scratch_n", ctypes.c_int64),
        ("trace", ctypes.c_void_p), ("trace_cap", _I32), ("fp32_parts", _I32),
        ("rank_plain", _I32), ("gaussian", _I32), ("log_std_min", _F32),
        ("log_std_max", _F32), ("amx", _I32),
    ]


class _Call(ctypes.Structure):
    """Mirror of `upd_call` in _update.c."""

    _fields_ = [
        ("obs", _P), ("action", _P), ("reward", _P), ("discount", _P), ("next_obs", _P),
        ("noise", _P),
        ("gamma", _F32), ("tau", _F32), ("noise_std", _F32), ("noise_clip", _F32),
        ("update_actor", _I32),
        ("beta1", _F32), ("beta2", _F32), ("eps", _F32),
        ("c_step", _F32), ("c_bias2_sqrt", _F32), ("a_step", _F32), ("a_bias2_sqrt", _F32),
        ("guided", _I32), ("k", _I32), ("rank", _I32), ("rde", _I32),
        ("alpha", _F32), ("mu", _F32), ("gag_mean", _I32), ("gag_scale", _I32),
        ("neighbours", _P), ("target_q", _P), ("opt", ctypes.c_void_p),
        ("sub", ctypes.c_void_p), ("a_opt", _P), ("metrics", _P), ("td_target", _P),
        ("actor_noise", _P), ("log_alpha", _P), ("alpha_m", _P), ("alpha_v", _P),
        ("t_step", _F32), ("t_bias2_sqrt", _F32), ("target_entropy", _F32),
    ]


def _ptr(t: torch.Tensor):
    return ctypes.cast(t.data_ptr(), _P)


# PyTorch's libraries, found without importing torch (configlib settles agent.precision
# with bf16_unsupported before anything needs torch itself)
_LIB_DIR = Path(importlib.util.find_spec("torch").origin).parent / "lib"


def _torch_version() -> str:
    import torch

    return torch.__version__


def _torch_symbol(name: str) -> int | None:
    """The address of `name` exported by PyTorch's CPU library (MKL in the x86 wheels)."""
    for lib in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        if (_LIB_DIR / lib).exists():
            try:
                return ctypes.cast(getattr(ctypes.CDLL(str(_LIB_DIR / lib)), name),
                                   ctypes.c_void_p).value
            except (OSError, AttributeError):
                return None
    return None


def _sgemm_address() -> int:
    """The BLAS sgemm_ that PyTorch itself calls."""
    address = _torch_symbol("sgemm_")
    if address is None:
        raise native.NativeBuildError(
            f"this PyTorch build ({_torch_version()}) exports no BLAS sgemm_ from {_LIB_DIR}: "
            "set --config.agent.backend=torch")
    return address


BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # either gives MKL's bf16 GEMM its hardware


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo ($IRA_CPUINFO: another file, for tests)."""
    path = os.environ.get("IRA_CPUINFO", "/proc/cpuinfo")
    try:
        text = Path(path).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return set(line.partition(":")[2].split())
    return set()


def bf16_unsupported(emulate: bool = False) -> str | None:
    """Why `agent.precision = "bf16"` cannot run here (one line), or None if it can;
    emulate: without bf16 instructions too (MKL's generic code, ~fp32 speed)."""
    if not emulate and not cpu_flags() & set(BF16_FLAGS):
        return ("agent.precision=bf16 needs a CPU with bf16 matrix instructions, and this one "
                f"has neither {' nor '.join(BF16_FLAGS)} (/proc/cpuinfo): set "
                "--config.agent.precision=fp32 (or, to study bf16's numerics at about fp32 speed, "
                "--config.agent.bf16_emulate=True)")
    if _torch_symbol("cblas_gemm_bf16bf16f32") is None:
        return (f"agent.precision=bf16 needs MKL's cblas_gemm_bf16bf16f32, which this PyTorch "
                f"build ({_torch_version()}) does not export from {_LIB_DIR}: set "
                "--config.agent.precision=fp32")
    return None


def amx_available(lib: ctypes.CDLL | None = None) -> bool:
    """Whether the bf16 products can run on the kernel's own AMX code (`amx_gemm` in
    _update.c) instead of MKL's bf16 GEMM: the CPU lists amx_bf16 (cpu_flags(), so that
    $IRA_CPUINFO can simulate a CPU without it) and the kernel was built with AMX and got
    the tile state from Linux (upd_amx_available())."""
    return "amx_bf16" in cpu_flags() and bool((lib or _load()).upd_amx_available())


def load() -> ctypes.CDLL:
    """The kernel, built on first use (native.load; raises native.NativeBuildError)."""
    return _load()


def buildable() -> bool:
    """Whether load() has what it needs, without building or loading anything: a cached
    build for this CPU, or gcc (native.buildable; how configlib settles agent.backend=auto)."""
    return native.buildable(_SOURCE, "upd")


def _load() -> ctypes.CDLL:
    lib = native.load(_SOURCE, "upd", _ABI, "native update", "--config.agent.backend=torch")
    lib.upd_scratch_floats.argtypes = [ctypes.POINTER(_Net)]
    lib.upd_scratch_floats.restype = ctypes.c_int64
    lib.upd_policy.argtypes = [ctypes.POINTER(_Net), _P, _P]
    lib.upd_policy.restype = ctypes.c_int
    lib.upd_update.argtypes = [ctypes.POINTER(_Net), ctypes.POINTER(_Call)]
    lib.upd_update.restype = ctypes.c_int
    lib.upd_sac_update.argtypes = [ctypes.POINTER(_Net), ctypes.POINTER(_Call)]
    lib.upd_sac_update.restype = ctypes.c_int
    lib.upd_sync.argtypes = [ctypes.POINTER(_Net)]
    lib.upd_sync.restype = ctypes.c_int
    lib.upd_amx_available.restype = ctypes.c_int
    lib.upd_gemm_loop.argtypes = [ctypes.POINTER(_Net), *[ctypes.c_int] * 6, ctypes.c_void_p,
                                  ctypes.c_void_p, _P, ctypes.c_int]
    lib.upd_gemm_loop.restype = ctypes.c_int
    if lib.upd_max_layers() != _MAXL:
        raise native.NativeBuildError("ira/_update.c and ira/native_update.py disagree on MAXL")
    _check_seam(lib)
    return lib


def constants() -> dict[str, int]:
    """The named constants this module shares with the kernel (checked by _check_seam)."""
    named = {"MAXL": _MAXL, "M_COUNT": M_COUNT,
             "RDE_NONE": RDE_NONE, "RDE_POLICY": RDE_POLICY, "RDE_REPLAY": RDE_REPLAY,
             "RDE_PEER": RDE_PEER,
             **{f"GAG_SCALE_{k.upper()}": v for k, v in GAG_SCALE.items()},
             **{f"PART_{k.upper()}": v for k, v in PARTS.items()}}
    for i, name in enumerate(("M_CRITIC", "M_TD", "M_Q1", "M_Q2", "M_Y", "M_ACTOR", "M_RDE",
                              "M_GAG", "M_QW", "M_GAGW", "M_ALPHA", "M_TEMPERATURE",
                              "M_ENTROPY")):
        named[name] = i
    return named


def seam(lib: ctypes.CDLL) -> tuple[dict, dict, dict]:
    """What the kernel reports of the seam: ({struct: sizeof}, {struct: {field: offset}},
    {constant: value}) for structs "upd_net" and "upd_call"."""
    lib.upd_seam_sizeof.argtypes = [ctypes.c_int]
    lib.upd_seam_sizeof.restype = ctypes.c_int64
    lib.upd_seam_count.argtypes = [ctypes.c_int]
    lib.upd_seam_count.restype = ctypes.c_int
    lib.upd_seam_entry.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(ctypes.c_int64)]
    lib.upd_seam_entry.restype = ctypes.c_char_p
    tables = []
    for which in range(3):
        value, entries = ctypes.c_int64(), {}
        for i in range(lib.upd_seam_count(which)):
            name = lib.upd_seam_entry(which, i, ctypes.byref(value)).decode()
            entries[name] = value.value
        tables.append(entries)
    sizes = {"upd_net": lib.upd_seam_sizeof(0), "upd_call": lib.upd_seam_sizeof(1)}
    return sizes, {"upd_net": tables[0], "upd_call": tables[1]}, tables[2]


def seam_mismatches(lib: ctypes.CDLL) -> list[str]:
    """Where the ctypes mirrors or the constants disagree with the kernel (empty: none)."""
    sizes, fields, consts = seam(lib)
    out = []
    for struct, mirror in (("upd_net", _Net), ("upd_call", _Call)):
        if sizes[struct] != ctypes.sizeof(mirror):
            out.append(f"sizeof({struct}) {sizes[struct]} vs {ctypes.sizeof(mirror)}")
        ours = {name: getattr(mirror, name).offset for name, _ in mirror._fields_}
        for name in sorted(set(ours) | set(fields[struct])):
            if ours.get(name) != fields[struct].get(name):
                out.append(f"{struct}.{name} at {fields[struct].get(name)} vs {ours.get(name)}")
    for name, value in constants().items():
        if consts.get(name) != value:
            out.append(f"{name} = {consts.get(name)} vs {value}")
    return out


def _check_seam(lib: ctypes.CDLL) -> None:
    bad = seam_mismatches(lib)
    if bad:
        raise native.NativeBuildError(
            f"ira/_update.c and ira/native_update.py disagree ({'; '.join(bad[:3])}): the "
            "kernel and its Python mirror are from different versions; reinstall the "
            "package, or set --config.agent.backend=torch")


def _is_sac(agent) -> bool:
    """The agent's update runs on the kernel's SAC entry point (`Learner.native_kernel`)."""
    return agent.native_kernel == "sac"


def unsupported(agent) -> str | None:
    """Why this agent's update cannot run natively, or None if it can."""
    if agent.device.type != "cpu":
        return f"it runs on the CPU, not {agent.device}"
    if not _is_sac(agent):
        if agent.representation == "infonce":
            return "it does not implement IRA(CL)'s InfoNCE term"
    if not 2 <= len(agent.actor.layers) <= _MAXL:
        return f"it needs 1 to {_MAXL - 1} hidden layers"
    return None


def from_config(agent, cfg) -> NativeUpdate | None:
    """The native update `agent` (Agent, SACAgent) gets from its `config.agent` section
    `cfg`, or None for the torch backend. The bf16 keys are read either way, so that a
    misspelt part fails on every backend."""
    fp32_parts, emulate = parse_parts(cfg.bf16_fp32_parts), cfg.bf16_emulate
    if cfg.backend != "native":
        return None
    return NativeUpdate(agent, cfg.precision, fp32_parts, emulate=emulate)


class NativeUpdate:
    """Runs `agent`'s updates through the kernel; holds the gradient and work buffers."""

    def __init__(self, agent, precision: str = "fp32",
                 fp32_parts: tuple[str, ...] = DEFAULT_FP32_PARTS, rank_delta: bool = True,
                 amx: bool | None = None, emulate: bool = False):
        """precision: fp32 | bf16; fp32_parts (bf16): parts kept in fp32 (PARTS);
        rank_delta=False (bf16, for measurements only) ranks without the delta split;
        amx (bf16): the products on the kernel's AMX code (True), in MKL (False), or the
        former where amx_available() (None); emulate (bf16): run on a CPU without bf16
        instructions too (bf16_unsupported)."""
        why = unsupported(agent)
        if why is not None:
            raise ValueError(f"agent.backend='native' cannot run this agent: {why}; set "
                             "--config.agent.backend=torch")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
        if precision == "bf16" and (why := bf16_unsupported(emulate)) is not None:
            raise native.NativeBuildError(why)
        self.agent = agent
        import torch

        self.precision = precision
        self.sac = _is_sac(agent)  # SAC's update (upd_sac_update), else the TD3 family's
        self.lib = _load()
        a, c = agent.actor, agent.critic
        b, act_dim = agent.batch_size, agent.act_dim
        k = agent.k if agent.uses_retrieval else 0
        # SAC has no target actor: the kernel's target-actor pointers alias the actor's
        actor_target_flat = agent.actor_flat if self.sac else agent.actor_target_flat
        self.actor_grad = torch.zeros_like(agent.actor_flat)
        self.critic_grad = torch.zeros_like(agent.critic_flat)
        self.metrics = torch.zeros(M_COUNT)
        self.pi = torch.zeros(b, act_dim)
        self.target_q = torch.zeros(b, max(k, 1))
        self.opt = torch.zeros(b, dtype=torch.int64)
        self.sub = torch.zeros(b, dtype=torch.int64)
        self.a_opt = torch.zeros(b, act_dim)
        self.td_target = torch.zeros(b)
        net = _Net()
        layers = len(a.layers)
        net.batch, net.members, net.layers = b, c.num_members, layers
        net.max_k = k if not self.sac and agent.anchor == "best_of_k" else 0
        if self.sac:
            net.gaussian = 1
            net.log_std_min, net.log_std_max = a.log_std_min, a.log_std_max
        net.asz[:layers + 1] = [a.layers[0].in_features] + [m.out_features for m in a.layers]
        net.csz[:layers + 1] = [c.weights[0].shape[1]] + [w.shape[2] for w in c.weights]

        def bind(flat: torch.Tensor, like: torch.Tensor, params, field: str) -> None:
            """net.<field>[i] = the slice of `flat` at params[i]'s offset inside `like`."""
            for i, p in enumerate(params):
                offset = (p.data_ptr() - like.data_ptr()) // 4
                getattr(net, field)[i] = _ptr(flat[offset:offset + p.numel()])

        aw, ab = [m.weight for m in a.layers], [m.bias for m in a.layers]
        cw, cb = list(c.weights), list(c.biases)
        for flat, prefix in ((agent.actor_flat, "a"), (actor_target_flat, "at"),
                             (self.actor_grad, "ag")):
            bind(flat, agent.actor_flat, aw, prefix + "w")
            bind(flat, agent.actor_flat, ab, prefix + "b")
        for flat, prefix in ((agent.critic_flat, "c"), (agent.critic_target_flat, "ct"),
                             (self.critic_grad, "cg")):
            bind(flat, agent.critic_flat, cw, prefix + "w")
            bind(flat, agent.critic_flat, cb, prefix + "b")
        ao, co = agent.actor_opt, agent.critic_opt
        net.a_flat, net.at_flat, net.ag_flat = map(
            _ptr, (agent.actor_flat, actor_target_flat, self.actor_grad))
        net.a_m, net.a_v = _ptr(ao.exp_avg), _ptr(ao.exp_avg_sq)
        net.c_flat, net.ct_flat, net.cg_flat = map(
            _ptr, (agent.critic_flat, agent.critic_target_flat, self.critic_grad))
        net.c_m, net.c_v = _ptr(co.exp_avg), _ptr(co.exp_avg_sq)
        net.a_n, net.c_n = agent.actor_flat.numel(), agent.critic_flat.numel()
        net.sgemm = _sgemm_address()
        self._flats = (agent.actor_flat, actor_target_flat, agent.critic_flat,
                       agent.critic_target_flat)
        if precision == "bf16":
            net.bf16, net.gemm_bf16 = 1, _torch_symbol("cblas_gemm_bf16bf16f32")
            can = amx_available(self.lib)
            if amx and not can:
                raise native.NativeBuildError("amx=True, but this CPU or kernel build has no "
                                              "AMX (amx_bf16 in /proc/cpuinfo, -march=native)")
            net.amx = int(can if amx is None else amx)
            if unknown := set(fp32_parts) - set(PARTS):
                raise ValueError(f"fp32_parts: unknown {sorted(unknown)}; choose from "
                                 f"{list(PARTS)}")
            net.fp32_parts = sum(PARTS[p] for p in set(fp32_parts))
            self.fp32_parts = tuple(fp32_parts)
            net.rank_plain = int(not rank_delta)
            # the bf16 shadows of the four parameter vectors, same layout (SAC: the
            # target actor's is the actor's)
            shadows = [torch.zeros(f.numel(), dtype=torch.bfloat16) for f in self._flats]
            if self.sac:
                shadows[1] = shadows[0]
            self.shadows = tuple(shadows)
            net.a_flat_h, net.at_flat_h, net.c_flat_h, net.ct_flat_h = (
                t.data_ptr() for t in self.shadows)
        count = int(self.lib.upd_scratch_floats(ctypes.byref(net)))
        self.scratch = torch.zeros(count + 16)
        start = (-self.scratch.data_ptr() // 4) % 16  # 64-byte aligned
        net.scratch = _ptr(self.scratch[start:])
        net.scratch_n = count
        if precision == "bf16":
            self.scratch_h = torch.zeros(count + 32, dtype=torch.bfloat16)
            start = (-self.scratch_h.data_ptr() // 2) % 32
            net.scratch_h = self.scratch_h[start:].data_ptr()
        self._versions: tuple[int, ...] | None = None  # of the flats when the shadows were made
        self._trace: torch.Tensor | None = None
        self.net = net

        call = _Call()
        call.gamma, call.tau = agent.gamma, agent.tau
        call.beta1, call.beta2, call.eps = ao.beta1, ao.beta2, ao.eps
        call.k, call.rank = max(k, 1), int(net.max_k > 0)
        if self.sac:  # the same Adam betas and eps for the three optimisers (FlatAdam's)
            to = agent.alpha_opt
            if {(o.beta1, o.beta2, o.eps) for o in (ao, co, to)} != {(ao.beta1, ao.beta2, ao.eps)}:
                raise ValueError("the native update needs one set of Adam betas and eps")
            call.log_alpha = _ptr(agent.log_alpha)
            call.alpha_m, call.alpha_v = _ptr(to.exp_avg), _ptr(to.exp_avg_sq)
            call.target_entropy = agent.target_entropy
        else:
            call.noise_std, call.noise_clip = agent.target_noise, agent.target_noise_clip
            call.rde = RDE_NONE
            if agent.representation == "rde":
                call.rde = RDE_POLICY if agent.rde_action == "policy" else RDE_REPLAY
            call.alpha, call.gag_mean = agent.alpha, int(agent.gag_reduction == "mean")
            if agent.peer_beta > 0:  # PEER: RDE's inner product against phi'(s', a')
                call.rde, call.alpha = RDE_PEER, agent.peer_beta
            call.gag_scale = GAG_SCALE[agent.gag_scale]
        call.target_q, call.a_opt = _ptr(self.target_q), _ptr(self.a_opt)
        call.opt, call.sub = self.opt.data_ptr(), self.sub.data_ptr()
        call.metrics, call.td_target = _ptr(self.metrics), _ptr(self.td_target)
        self.call = call
        self._obs: torch.Tensor | None = None

    @staticmethod
    def _check(t: torch.Tensor) -> torch.Tensor:
        """t as contiguous float32 (a copy only if it is not already)."""
        import torch

        if t.dtype != torch.float32 or not t.is_contiguous():
            t = t.float().contiguous()
        return t

    def _check_batch(self, obs: torch.Tensor) -> None:
        if obs.shape[0] != self.net.batch:
            raise ValueError(f"the native update was built for batches of {self.net.batch}, "
                             f"got {obs.shape[0]}")

    def _require(self, sac: bool) -> None:
        if self.sac != sac:
            raise TypeError(f"this NativeUpdate runs {'SAC' if self.sac else 'TD3-family'} "
                            f"updates: call {'update_sac' if self.sac else 'update'}()")

    def _sync_shadows(self) -> None:
        """bf16: rebuilds the parameters' shadows if a torch op wrote the parameters since
        the kernel last did (the kernel's own writes keep them current)."""
        if self.precision != "bf16":
            return
        versions = tuple(f._version for f in self._flats)
        if versions != self._versions:
            self.lib.upd_sync(ctypes.byref(self.net))
            self._versions = versions

    def start_trace(self, capacity: int = 512) -> None:
        """Records the shape and precision of every matrix product from now on."""
        import torch

        self._trace = torch.zeros(1 + 6 * capacity, dtype=torch.int32)
        self.net.trace, self.net.trace_cap = self._trace.data_ptr(), capacity

    def stop_trace(self) -> list[tuple[int, int, int, int, int, bool]]:
        """The products since start_trace(): (ta, tb, M, N, K, in bf16) each, as mm() in
        _update.c calls them (row-major C[M, N] = op(A)[M, K] op(B)[K, N])."""
        trace, count = self._trace, int(self._trace[0])
        self.net.trace, self.net.trace_cap, self._trace = None, 0, None
        if count > (trace.numel() - 1) // 6:
            raise ValueError(f"the trace holds {(trace.numel() - 1) // 6} products, {count} ran")
        rows = trace[1:1 + 6 * count].view(count, 6).tolist()
        return [(*r[:5], bool(r[5])) for r in rows]

    def time_product(self, ta: int, tb: int, m: int, n: int, k: int, bf16: bool,
                     reps: int) -> float:
        """Seconds per product C[m, n] = op(A)[m, k] op(B)[k, n] (a trace entry) on random
        operands, through the kernel's own BLAS call, in bf16 or fp32 (tools/bench.py)."""
        import torch

        dtype = torch.bfloat16 if bf16 else torch.float32
        a = torch.randn(k * m, dtype=dtype)
        b = torch.randn(k * n, dtype=dtype)
        c = torch.zeros(m * n)
        args = (ctypes.byref(self.net), int(bf16), ta, tb, m, n, k, a.data_ptr(), b.data_ptr(),
                _ptr(c))
        if self.lib.upd_gemm_loop(*args, 1):
            raise native.NativeBuildError("no bf16 GEMM" if bf16 else "no sgemm_")
        start = time.perf_counter()
        self.lib.upd_gemm_loop(*args, reps)
        return (time.perf_counter() - start) / reps

    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        """pi(obs) [B, A] for a guided update's retrieval (a buffer the next call reuses)."""
        self._require(sac=False)
        self._check_batch(obs)
        self._sync_shadows()
        self._obs = obs  # the update must see the same states
        if self.lib.upd_policy(ctypes.byref(self.net), _ptr(self._check(obs)), _ptr(self.pi)):
            raise native.NativeBuildError("the native update has no sgemm_")
        return self.pi

    def update(self, batch, noise: torch.Tensor, update_actor: bool,
               neighbours: torch.Tensor | None = None, mu: float = 0.0) -> torch.Tensor:
        """One update on `batch` (see Agent.update); noise [B, A] standard normal draws;
        `neighbours` [B, K, A] of `policy(batch.obs)` for a guided update.

        Returns the metrics vector [M_COUNT] (slots M_*), overwritten by the next call, as are
        `td_target` [B] (Eq. 10's y) and, after a guided update, the ranking's `target_q`,
        `opt`, `sub` and `a_opt`.
        """
        agent = self.agent
        self._require(sac=False)
        self._check_batch(batch.obs)
        if neighbours is not None and batch.obs is not self._obs:
            raise ValueError("a guided native update needs policy(batch.obs) first")
        tensors = [self._check(t) for t in (batch.obs, batch.action, batch.reward,
                                             batch.discount, batch.next_obs, noise)]
        c = self.call
        c.guided = int(neighbours is not None)
        if neighbours is not None:
            neighbours = self._check(neighbours)
            tensors.append(neighbours)
            c.neighbours, c.mu = _ptr(neighbours), mu
        c.obs, c.action, c.reward, c.discount, c.next_obs, c.noise = map(_ptr, tensors[:6])
        co, ao = agent.critic_opt, agent.actor_opt
        co.steps += 1
        c.c_step, c.c_bias2_sqrt = co.step_scalars()
        c.update_actor = int(update_actor)
        if update_actor:
            ao.steps += 1
            c.a_step, c.a_bias2_sqrt = ao.step_scalars()
        self._sync_shadows()
        status = self.lib.upd_update(ctypes.byref(self.net), ctypes.byref(c))
        if status != 0:
            raise native.NativeBuildError(f"the native update failed (status {status})")
        return self.metrics

    def update_sac(self, batch, noise: torch.Tensor,
                   actor_noise: torch.Tensor | None) -> torch.Tensor:
        """One SAC update on `batch` (see SACAgent.update): noise [B, A] the standard normal
        draws of a' ~ pi(.|s'), actor_noise [B, A] those of the actor step's a ~ pi(.|s)
        (None: no actor and temperature step this time). Works in place on the agent's
        parameters, Adam moments and step counts, log(alpha) included.

        Returns the metrics vector [M_COUNT] (slots M_*; M_ACTOR, M_TEMPERATURE and M_ENTROPY
        only after an actor step), overwritten by the next call, as is `td_target` [B].
        """
        agent = self.agent
        self._require(sac=True)
        self._check_batch(batch.obs)
        update_actor = actor_noise is not None
        tensors = [self._check(t) for t in (batch.obs, batch.action, batch.reward,
                                             batch.discount, batch.next_obs, noise,
                                             actor_noise if update_actor else noise)]
        c = self.call
        c.obs, c.action, c.reward, c.discount, c.next_obs, c.noise, c.actor_noise = map(
            _ptr, tensors)
        co, ao, to = agent.critic_opt, agent.actor_opt, agent.alpha_opt
        co.steps += 1
        c.c_step, c.c_bias2_sqrt = co.step_scalars()
        c.update_actor = int(update_actor)
        if update_actor:
            ao.steps += 1
            c.a_step, c.a_bias2_sqrt = ao.step_scalars()
            to.steps += 1
            c.t_step, c.t_bias2_sqrt = to.step_scalars()
        self._sync_shadows()
        status = self.lib.upd_sac_update(ctypes.byref(self.net), ctypes.byref(c))
        if status != 0:
            raise native.NativeBuildError(f"the native update failed (status {status})")
        return self.metrics
