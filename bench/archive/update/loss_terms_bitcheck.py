r"""The native update's loss terms give the same bits as at an earlier commit: parameters and
every metric slot (issue 41: the loss terms of ira/_update.c as named functions).

  python bench/archive/update/loss_terms_bitcheck.py --base 424edeb

bench/fp32_bitcheck.py compares the four parameter vectors of six TD3-family cases; this
adds the variants whose terms it does not reach (ira.gag_scale "q" and "grad", the "mean"
GAG reduction, RDE off, DDPG's IRA, PEER, SAC with the temperature step, twin and single
critic) and the kernel's whole metrics vector (M_*, every slot, after every update: the
terms' values, not only their gradients). Each tree runs in its own process with its own
kernel build (`git archive BASE` into a temporary directory), one thread, fp32.
"""

import argparse
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))))
# (algorithm, agent keys, ira keys) for tests/test_native_update.py's config(); "sac" cases
# go through tests/test_native_sac.py's config() with the agent keys
CASES = [("td3", {"policy_delay": 2}, None), ("ira", {}, None),
         ("ira", {}, {"gag_scale": "q"}), ("ira", {}, {"gag_scale": "grad"}),
         ("ira", {}, {"gag_reduction": "mean", "rde_action": "replay", "k": 3}),
         ("ira", {}, {"representation": "none"}), ("ira_ddpg", {}, None),
         ("nntd3", {}, {"gag_scale": "q"}), ("ddpg", {}, None), ("peer", {}, None),
         ("sac", {}, None), ("sac", {"policy_delay": 2, "critics": 1}, None)]
SNIPPET = r"""
import sys, torch
sys.path.insert(0, sys.argv[1])
from tests.test_native_update import config, make_agent, batches
from tests import test_native_sac as ts
from ira.sac import SACAgent
torch.set_num_threads(1)
out = {}
for alg, kw, ira in CASES:
    if alg == "sac":
        a = SACAgent(ts.config(hidden=(64, 64), **kw), ts.OBS, ts.ACT, 3)
        data = ts.batches(6, 64)
    else:
        a = make_agent(config(algorithm=alg, hidden=(64, 64), ira=ira, **kw))
        data = batches(6, 64)
    metrics = []
    for b in data:
        a.update(b)
        metrics.append(a._native.metrics.clone())
    state = [a.actor_flat, a.critic_flat, a.critic_target_flat]
    state += [a.log_alpha.detach()] if alg == "sac" else [a.actor_target_flat]
    out[f"{alg} {kw} {ira}"] = {"state": state, "metrics": torch.stack(metrics)}
torch.save(out, sys.argv[2])
"""


def run(tree: str, out: str) -> None:
    code = f"CASES = {CASES!r}\n{SNIPPET}"
    subprocess.run([sys.executable, "-c", code, tree, out], cwd=tree, check=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="the commit to compare with")
    args = p.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        subprocess.run(f"git archive {args.base} | tar -x -C {base}", shell=True, check=True,
                       cwd=ROOT)
        run(base, os.path.join(tmp, "base.pt"))
        run(ROOT, os.path.join(tmp, "this.pt"))
        a = torch.load(os.path.join(tmp, "base.pt"))
        b = torch.load(os.path.join(tmp, "this.pt"))
    def bits(x):  # the float32 bits, so that -0.0 and 0.0 (and NaN payloads) count as different
        return x.contiguous().view(torch.int32)

    same = True
    for key in a:
        sa, sb = a[key], b[key]
        state = all(torch.equal(bits(x), bits(y)) for x, y in zip(sa["state"], sb["state"]))
        metrics = torch.equal(bits(sa["metrics"]), bits(sb["metrics"]))
        nonzero = int((sa["metrics"] != 0).any(dim=0).sum())
        same &= state and metrics
        print(f"{key:62s} parameters {'identical' if state else 'DIFFER'}, "
              f"metrics {'identical' if metrics else 'DIFFER'} ({nonzero} slots nonzero)")
    print(f"native fp32 loss terms at {args.base} vs this tree: "
          f"{'bit-identical' if same else 'DIFFERENT'}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
