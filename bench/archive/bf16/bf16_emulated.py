r"""What `agent.bf16_emulate=True` costs: the native IRA update in fp32 and in bf16 on this CPU,
side by side in one process, interleaved rounds, one thread.

  python bench/archive/bf16/bf16_emulated.py --rounds 20 \
      > bench/archive/bf16/bf16_emulated_amd_epyc.log

On a CPU without bf16 instructions, bf16 runs MKL's generic code for cblas_gemm_bf16bf16f32
(the same rounding as the hardware's; `tests/test_native_bf16.py`). This says what that path
costs against fp32 (it is for studying bf16's numerics, not for speed), for the default parts
kept in fp32 and for the whole critic step in fp32 as well (`agent.bf16_fp32_parts`). On a
CPU with bf16 instructions the same script times the hardware path instead (it says which).
Random data, walker-walk's sizes (24 observations, 6 actions), batch 256, k = 10, a full
explored-action buffer; the IRA update includes its k-NN search, as in training.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

from configs import base  # noqa: E402
from ira import configlib, native_update  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ActionBuffer  # noqa: E402
from ira.retrieval import KNNIndex  # noqa: E402
from tools.bench import random_replay  # noqa: E402

OBS, ACT, B, N = 24, 6, 256, 200_000
KINDS = {  # name: (precision, agent.bf16_fp32_parts)
    "fp32": ("fp32", "policy+q1"),
    "bf16": ("bf16", "policy+q1"),
    "bf16, critic step fp32": ("bf16", "policy+q1+critic_fwd+critic_bwd"),
}


def build(precision: str, parts: str, g: torch.Generator):
    c = base.get_config("walker", "walk", "ira")
    c.agent.backend, c.agent.precision, c.agent.bf16_emulate = "native", precision, True
    c.agent.bf16_fp32_parts = parts
    c.num_steps = 10**7
    c = configlib.resolve(c)
    replay, _ = random_replay(OBS, ACT)
    buf = ActionBuffer(N, ACT)
    buf.add(torch.rand(N, ACT, generator=g) * 2 - 1)
    agent = Agent(c, OBS, ACT, seed=0, action_buffer=buf, index=KNNIndex(buf, metric="linf"))
    return agent, replay, buf


def cpu_model() -> str:
    with open("/proc/cpuinfo") as f:
        return next((ln.partition(":")[2].strip() for ln in f if ln.startswith("model name")),
                    "unknown")


def time_updates(agent, replay, buf, stream, count):
    t = time.perf_counter()
    for i in range(count):
        buf.add(stream[i % stream.shape[0]:i % stream.shape[0] + 1])
        agent.update(replay.sample(B))
    return (time.perf_counter() - t) / count


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--updates", type=int, default=20, help="per kind per round")
    args = p.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    setups = {name: build(*spec, g) for name, spec in KINDS.items()}
    stream = torch.rand(10_000, ACT, generator=g) * 2 - 1
    hardware = native_update.bf16_unsupported() is None
    path = "yes (the hardware path)" if hardware else "no (emulated)"
    print(f"CPU: {cpu_model()}; bf16 instructions: {path}; "
          f"AMX: {native_update.amx_available()}")
    # one 256^3 product through the kernel's BLAS call: bf16 equals fp32 on the rounded inputs?
    native = setups["bf16"][0]._native
    x, y = (torch.randn(256, 256, generator=g).bfloat16() for _ in range(2))
    out = torch.zeros(256, 256)
    native.lib.upd_gemm_loop(native_update.ctypes.byref(native.net), 1, 0, 0, 256, 256, 256,
                             x.data_ptr(), y.data_ptr(), native_update._ptr(out), 1)
    diff = (out - x.float() @ y.float()).abs().max().item()
    prod = {bf16: [native.time_product(0, 0, 256, 256, 256, bf16, 50)
                   for _ in range(args.rounds)] for bf16 in (False, True)}
    print(f"256^3 product, bf16 inputs: max |bf16 GEMM - fp32 GEMM of the same values| = "
          f"{diff:g}; fp32 {1e6 * statistics.median(prod[False]):.0f} us, bf16 "
          f"{1e6 * statistics.median(prod[True]):.0f} us (median of {args.rounds} x 50)")
    for agent, replay, buf in setups.values():
        time_updates(agent, replay, buf, stream, 20)  # warm-up
    times = {name: [] for name in setups}
    for _ in range(args.rounds):
        for name, (agent, replay, buf) in setups.items():
            times[name].append(time_updates(agent, replay, buf, stream, args.updates))
    ref = statistics.median(times["fp32"])
    print(f"IRA native update, walker sizes ({OBS}/{ACT}), batch {B}, median of {args.rounds} "
          f"rounds x {args.updates} updates, one thread")
    print(f"{'precision':26} {'ms':>7} {'min ms':>7} {'/ fp32':>7}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:26} {1e3 * med:7.2f} {1e3 * min(ts):7.2f} {med / ref:7.2f}")


if __name__ == "__main__":
    main()
