r"""Whole native bf16 updates with the products on the kernel's AMX code vs in MKL's bf16
GEMM, at the sizes of tools/bench.py (256-wide, batch 256, cheetah 17/6 and humanoid 67/21;
IRA with k = 10 on the saturated action set): the four parameter vectors after 10 updates
from the same state and batches, compared bit for bit (issue 15: the equivalence measured
on MKL's path, bench/bf16_equivalence.log, carries over where the two agree exactly).

  python bench/archive/bf16/amx_vs_mkl.py

Both accumulate the exact bf16 x bf16 products in K order in fp32; nothing forces the same
order, so this is an observation about this MKL, not a guarantee (tests/test_amx.py holds
them to the accumulation bound only). 1 torch thread.
"""

import os

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from ira import native_update as nu  # noqa: E402
from tools import bench  # noqa: E402


def run(task: str, kind: str, amx: bool) -> list[torch.Tensor]:
    agent, replay, buf, stream = bench.build(kind, *bench.SIZES[task])
    parts = () if kind.endswith("_bf16all") else nu.DEFAULT_FP32_PARTS
    agent._native = nu.NativeUpdate(agent, "bf16", fp32_parts=parts, amx=amx)
    bench.time_updates(agent, replay, buf, stream, 10, 0)
    return [f.clone() for f in agent._native._flats]


def main() -> None:
    torch.set_num_threads(1)
    if not nu.amx_available():
        raise SystemExit("error: needs a CPU with amx_bf16 and a kernel built with -march=native")
    for task in bench.SIZES:
        for kind in ("td3_d2_bf16", "td3_d1_bf16", "ira_bf16", "td3_d1_bf16all", "ira_bf16all"):
            a, m = run(task, kind, True), run(task, kind, False)
            same = all(torch.equal(x, y) for x, y in zip(a, m))
            diff = max((x - y).abs().max().item() for x, y in zip(a, m))
            print(f"{task:9} {kind:15} AMX vs MKL after 10 updates: "
                  f"{'bit-identical' if same else f'max |difference| {diff:.3g}'}", flush=True)


if __name__ == "__main__":
    main()
