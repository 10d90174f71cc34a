r"""The native fp32 update gives the same bits as at an earlier commit (issue 15: "the fp32
path's numbers must not change").

  python bench/fp32_bitcheck.py [--base 3731f25] [--precision bf16]

Runs six native fp32 updates of TD3 (d = 2), IRA (RDE at pi(s) and at the replayed action),
NNTD3, DDPG and PEER from the same seeds and batches (tests/test_native_update.py's helpers,
hidden 64) in this tree and in `git archive BASE` (each in its own process, its own kernel build),
and compares the four parameter vectors bit for bit. `--precision bf16` does the same for
the bf16 update on MKL's path, on a CPU without amx_bf16 simulated through $IRA_CPUINFO
(AVX512-BF16 only): the path whose numbers the AMX code must leave unchanged.
"""

import argparse
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = [("td3", {"policy_delay": 2}, None), ("ira", {}, None),
         ("ira", {}, {"rde_action": "replay", "k": 3}), ("nntd3", {}, None),
         ("ddpg", {}, None), ("peer", {}, None)]
SNIPPET = r"""
import sys, torch
from tests.test_native_update import config, make_agent, batches
torch.set_num_threads(1)
out = {}
for alg, kw, ira in CASES:
    extra = {"precision": PRECISION} if PRECISION != "fp32" else {}
    a = make_agent(config(algorithm=alg, hidden=(64, 64), ira=ira, **kw, **extra))
    for b in batches(6, 64):
        a.update(b)
    out[f"{alg} {ira}"] = [a.actor_flat, a.critic_flat, a.actor_target_flat,
                           a.critic_target_flat]
torch.save(out, sys.argv[2])
"""


def run(tree: str, out: str, precision: str, env: dict[str, str]) -> None:
    code = f"CASES = {CASES!r}\nPRECISION = {precision!r}\n{SNIPPET}"
    subprocess.run([sys.executable, "-c", code, tree, out], cwd=tree, check=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1", **env})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", default="3731f25", help="the commit to compare with")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="bf16: the bf16 update on MKL's path (no amx_bf16, simulated)")
    a = p.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        env = {}
        if a.precision == "bf16":
            fake = os.path.join(tmp, "cpuinfo")
            with open(fake, "w") as f:
                f.write("flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_bf16\n")
            env["IRA_CPUINFO"] = fake
        base = os.path.join(tmp, "base")
        os.mkdir(base)
        archive = subprocess.run(["git", "archive", a.base], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", base], input=archive, check=True)
        run(base, os.path.join(tmp, "base.pt"), a.precision, env)
        run(ROOT, os.path.join(tmp, "here.pt"), a.precision, env)
        old = torch.load(os.path.join(tmp, "base.pt"))
        new = torch.load(os.path.join(tmp, "here.pt"))
    names = ("actor", "critic", "actor_target", "critic_target")
    same = True
    for case in old:
        eq = [torch.equal(x, y) for x, y in zip(old[case], new[case])]
        same &= all(eq)
        print(f"{case:45} " + ", ".join(f"{n} {'identical' if e else 'DIFFERENT'}"
                                         for n, e in zip(names, eq)))
    what = "native fp32" if a.precision == "fp32" else "native bf16 on MKL's path"
    print(f"{what} at {a.base} vs this tree: {'bit-identical' if same else 'DIFFERENT'}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
