r"""Does torch.compile speed up the twin-critic loss's forward + backward on this CPU?

  python bench/archive/update/compile_probe.py

Times `flat_grad(td_loss(critic(obs, act)), params)` (the critic half of a TD3 update,
cheetah sizes, batch 256, 1 torch thread) eagerly and through `torch.compile` (inductor),
interleaved in 10 rounds of 100, and prints the medians. Used to decide whether compiling
the update is worth its start-up time and recompilations (bench/README.md).
"""

import statistics
import time

import torch

from ira.networks import EnsembleCritic, flat_grad  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    b, o, a = 256, 17, 6
    critic = EnsembleCritic(o, a, 2)
    params = list(critic.parameters())
    obs, act, target = torch.randn(b, o), torch.rand(b, a) * 2 - 1, torch.randn(b)

    def loss_fn(obs, act, target):
        return ((critic(obs, act) - target) ** 2).mean(1).sum()

    fns = {"eager": loss_fn, "compiled": torch.compile(loss_fn)}
    for f in fns.values():
        for _ in range(20):
            flat_grad(f(obs, act, target), params)
    times = {k: [] for k in fns}
    for _ in range(10):
        for name, f in fns.items():
            t = time.perf_counter()
            for _ in range(100):
                flat_grad(f(obs, act, target), params)
            times[name].append((time.perf_counter() - t) / 100 * 1e3)
    for name, ts in times.items():
        print(f"{name:9} {statistics.median(ts):.3f} ms (min {min(ts):.3f})")
    diff = (flat_grad(fns["eager"](obs, act, target), params)
            - flat_grad(fns["compiled"](obs, act, target), params)).abs().max().item()
    ratio = statistics.median(times["compiled"]) / statistics.median(times["eager"])
    print(f"ratio compiled/eager {ratio:.2f}, max gradient difference {diff:.1e}")


if __name__ == "__main__":
    main()
