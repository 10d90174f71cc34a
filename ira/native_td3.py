"""`agent.backend = "native"`: the plain TD3 / DDPG update as one call into ira/_td3.c.

`Agent.update` with the torch backend is the reference; this is the same update (target
policy smoothing, clipped double-Q target, squared TD error, Q1's policy gradient, Adam,
Polyak) with hand-written backward passes and the elementwise work fused into a few loops
around the same BLAS `sgemm_` that PyTorch calls, so that an update costs little more than
its matrix products (bench/README.md). It works in place on the Agent's own tensors (flat
parameters, Adam moments, step counts), so checkpoints, evaluation and metrics do not
know which backend ran. The target-policy noise is still drawn by the Agent's generator,
so both backends consume the same random stream; results agree to float rounding, not
bit for bit (tests/test_native_td3.py).

Only for what the kernel implements: CPU, TD3 or DDPG without retrieval or PEER, up to
`td3_max_layers()` linear layers per network; anything else is refused at start-up.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from ira import native

_SOURCE = Path(__file__).with_name("_td3.c")
_ABI = 1  # must match TD3_ABI in _td3.c
_MAXL = 8

_P = ctypes.POINTER(ctypes.c_float)
_ARR = _P * _MAXL


class _Net(ctypes.Structure):
    _fields_ = [
        ("batch", ctypes.c_int32), ("members", ctypes.c_int32), ("layers", ctypes.c_int32),
        ("asz", ctypes.c_int32 * (_MAXL + 1)), ("csz", ctypes.c_int32 * (_MAXL + 1)),
        ("aw", _ARR), ("ab", _ARR), ("atw", _ARR), ("atb", _ARR), ("agw", _ARR), ("agb", _ARR),
        ("cw", _ARR), ("cb", _ARR), ("ctw", _ARR), ("ctb", _ARR), ("cgw", _ARR), ("cgb", _ARR),
        ("a_flat", _P), ("at_flat", _P), ("ag_flat", _P), ("a_m", _P), ("a_v", _P),
        ("c_flat", _P), ("ct_flat", _P), ("cg_flat", _P), ("c_m", _P), ("c_v", _P),
        ("a_n", ctypes.c_int64), ("c_n", ctypes.c_int64),
        ("scratch", _P), ("sgemm", ctypes.c_void_p),
    ]


class _Call(ctypes.Structure):
    _fields_ = [
        ("obs", _P), ("action", _P), ("reward", _P), ("discount", _P), ("next_obs", _P),
        ("noise", _P),
        ("gamma", ctypes.c_float), ("tau", ctypes.c_float), ("noise_std", ctypes.c_float),
        ("noise_clip", ctypes.c_float), ("update_actor", ctypes.c_int32),
        ("beta1", ctypes.c_float), ("beta2", ctypes.c_float), ("eps", ctypes.c_float),
        ("c_step", ctypes.c_float), ("c_bias2_sqrt", ctypes.c_float),
        ("a_step", ctypes.c_float), ("a_bias2_sqrt", ctypes.c_float),
        ("metrics", _P),
    ]


def _ptr(t: torch.Tensor) -> ctypes.POINTER(ctypes.c_float):
    return ctypes.cast(t.data_ptr(), _P)


def _sgemm_address() -> int:
    """The address of the BLAS sgemm_ inside PyTorch's CPU library (MKL on x86 wheels)."""
    lib_dir = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        if (lib_dir / name).exists():
            try:
                return ctypes.cast(ctypes.CDLL(str(lib_dir / name)).sgemm_, ctypes.c_void_p).value
            except (OSError, AttributeError):
                break
    raise native.NativeBuildError(
        f"this PyTorch build ({torch.__version__}) exports no BLAS sgemm_ from {lib_dir}: "
        "set --config.agent.backend=torch")


def _load() -> ctypes.CDLL:
    lib = native.load(_SOURCE, "td3", _ABI, "native TD3 update")
    lib.td3_scratch_floats.argtypes = [ctypes.POINTER(_Net)]
    lib.td3_scratch_floats.restype = ctypes.c_int64
    lib.td3_update.argtypes = [ctypes.POINTER(_Net), ctypes.POINTER(_Call)]
    lib.td3_update.restype = ctypes.c_int
    if lib.td3_max_layers() != _MAXL:
        raise native.NativeBuildError("ira/_td3.c and ira/native_td3.py disagree on MAXL")
    return lib


def unsupported(agent) -> str | None:
    """Why this agent's update cannot run natively, or None if it can."""
    if agent.device.type != "cpu":
        return f"it runs on the CPU, not {agent.device}"
    if agent.uses_retrieval or agent.peer_beta > 0:
        return "it implements plain TD3 / DDPG (no retrieval, RDE, GAG or PEER)"
    if len(agent.actor.layers) > _MAXL:
        return f"it supports up to {_MAXL - 1} hidden layers"
    return None


class NativeTD3:
    """Runs `agent`'s updates through the kernel; holds the gradient and work buffers."""

    def __init__(self, agent):
        why = unsupported(agent)
        if why is not None:
            raise ValueError(f"agent.backend='native' cannot run {type(agent).__name__} here: "
                             f"{why}; set --config.agent.backend=torch")
        self.agent = agent
        self.lib = _load()
        a, c = agent.actor, agent.critic
        self.actor_grad = torch.zeros_like(agent.actor_flat)
        self.critic_grad = torch.zeros_like(agent.critic_flat)
        self.metrics = torch.zeros(5)
        net = _Net()
        layers = len(a.layers)
        net.batch, net.members, net.layers = agent.batch_size, c.num_members, layers
        sizes_a = [a.layers[0].in_features] + [layer.out_features for layer in a.layers]
        sizes_c = [c.weights[0].shape[1]] + [w.shape[2] for w in c.weights]
        net.asz[:layers + 1] = sizes_a
        net.csz[:layers + 1] = sizes_c

        def views(flat: torch.Tensor, like: torch.Tensor, params) -> list[torch.Tensor]:
            """The slices of `flat` at the offsets `params` have inside `like`."""
            base = like.data_ptr()
            out = []
            for p in params:
                off = (p.data_ptr() - base) // 4
                out.append(flat[off:off + p.numel()])
            return out

        actor_w = [layer.weight for layer in a.layers]
        actor_b = [layer.bias for layer in a.layers]
        for flat, wf, bf in ((agent.actor_flat, "aw", "ab"),
                             (agent.actor_target_flat, "atw", "atb"),
                             (self.actor_grad, "agw", "agb")):
            for i, t in enumerate(views(flat, agent.actor_flat, actor_w)):
                getattr(net, wf)[i] = _ptr(t)
            for i, t in enumerate(views(flat, agent.actor_flat, actor_b)):
                getattr(net, bf)[i] = _ptr(t)
        for flat, wf, bf in ((agent.critic_flat, "cw", "cb"),
                             (agent.critic_target_flat, "ctw", "ctb"),
                             (self.critic_grad, "cgw", "cgb")):
            for i, t in enumerate(views(flat, agent.critic_flat, list(c.weights))):
                getattr(net, wf)[i] = _ptr(t)
            for i, t in enumerate(views(flat, agent.critic_flat, list(c.biases))):
                getattr(net, bf)[i] = _ptr(t)
        ao, co = agent.actor_opt, agent.critic_opt
        net.a_flat, net.at_flat, net.ag_flat = map(
            _ptr, (agent.actor_flat, agent.actor_target_flat, self.actor_grad))
        net.a_m, net.a_v = _ptr(ao.exp_avg), _ptr(ao.exp_avg_sq)
        net.c_flat, net.ct_flat, net.cg_flat = map(
            _ptr, (agent.critic_flat, agent.critic_target_flat, self.critic_grad))
        net.c_m, net.c_v = _ptr(co.exp_avg), _ptr(co.exp_avg_sq)
        net.a_n, net.c_n = agent.actor_flat.numel(), agent.critic_flat.numel()
        net.sgemm = _sgemm_address()
        self.scratch = torch.zeros(int(self.lib.td3_scratch_floats(ctypes.byref(net))) + 16)
        offset = (-self.scratch.data_ptr() // 4) % 16  # 64-byte aligned start
        net.scratch = _ptr(self.scratch[offset:])
        self.net = net
        self._keep = [self.actor_grad, self.critic_grad, self.scratch]
        call = _Call()
        call.gamma, call.tau = agent.gamma, agent.tau
        call.noise_std, call.noise_clip = agent.target_noise, agent.target_noise_clip
        call.beta1, call.beta2, call.eps = ao.beta1, ao.beta2, ao.eps
        call.metrics = _ptr(self.metrics)
        self.call = call

    def update(self, batch, noise: torch.Tensor, update_actor: bool) -> torch.Tensor:
        """One update on `batch` (see Agent.update); noise [B, A] standard normal.

        Returns the metrics vector [5]: critic loss, mean Q1, mean Q2, mean target, actor loss
        (the actor loss only when `update_actor`). It is overwritten by the next call.
        """
        agent = self.agent
        tensors = (batch.obs, batch.action, batch.reward, batch.discount, batch.next_obs, noise)
        if any(t.dtype != torch.float32 or not t.is_contiguous() for t in tensors):
            tensors = tuple(t.float().contiguous() for t in tensors)
        if tensors[0].shape[0] != self.net.batch:
            raise ValueError(f"the native update was built for batches of {self.net.batch}, "
                             f"got {tensors[0].shape[0]}")
        c = self.call
        c.obs, c.action, c.reward, c.discount, c.next_obs, c.noise = map(_ptr, tensors)
        co, ao = agent.critic_opt, agent.actor_opt
        co.steps += 1
        c.c_step, c.c_bias2_sqrt = co.step_scalars()
        c.update_actor = int(update_actor)
        if update_actor:
            ao.steps += 1
            c.a_step, c.a_bias2_sqrt = ao.step_scalars()
        if self.lib.td3_update(ctypes.byref(self.net), ctypes.byref(c)) != 0:
            raise native.NativeBuildError("the native TD3 update has no sgemm_")
        return self.metrics
