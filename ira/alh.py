"""ALH (Quang & Lauw, "Augmenting Decision with Hypothesis in Reinforcement Learning",
ICML 2024), the online variant on TD3, as the authors' `code/online/memTD3.py` and `main.py`.

The actor and the twin critics see a *hypothesis* h [H] next to the state: pi(s, h),
Q_i(s, a, h). A hypothesis is an embedding of a set of transitions x = (s, a, r):
  - each transition is encoded and normalised, e = normalise(M(x)) (M: an MLP with sigmoid
    hidden layers), and a set's hypothesis is the mean of its e (`set_hypothesis`);
  - a hypothesis is extended incrementally by new transitions as
    h <- normalise(mean(e_new) + h) (`extend`); acting, the policy starts from a learnt prior
    h_0 and extends h by every transition it makes (the "adaptive rollout");
  - a decoder D reconstructs transitions from a noisy copy and a hypothesis,
    x_hat = D(x + noise, h) (`denoising_noise`, `reconstruction_loss`): the hypothesis is
    what tells D about the environment.
One `update(batch)`:
  1. every `alh.train_every`-th update, the memory step on the batch's (s, a, r)
     (`memory_step`): the batch split at a random point into o_1 | o_2, h_1 = the hypothesis
     of o_1, h = h_1 extended by o_2; D reconstructs o_1 from h_1 and the whole batch from h,
     and both hypotheses are pushed away from h_0 (the diversity term); one Adam step on
     M and D. Then h_0 takes an Adam step on reconstructing the batch from h_0 alone;
  2. each sample i gets the hypothesis of a random subset of the batch that contains it
     (`subset_indices`, `alh.subset_size` transitions, no gradient);
  3. a TD3 update (`ira.agent.Agent`, built for observations [s, h]) on the batch with
     s -> [s, h_i] and s' -> [s', h_i].

The paper's method text is not stored where this project can read it (only its abstract and
a summary naming "Algorithm 1 Adaptive rollout" and "Algorithm 2 Empirical ALH algorithm"),
so nothing below carries the paper's equation numbers: every term is the authors' code,
named by its function there. WORKSPACE.md ("ALH") lists what follows the code, what we
changed and why.

Shapes: B batch, O obs, A action, D = O + A + 1 transition features, H hypothesis dim.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ira import metric_keys as mk
from ira.agent import Agent
from ira.algorithms import LearnerDefaults
from ira.buffers import Batch
from ira.networks import _uniform_, flat_grad, flatten_parameters_
from ira.optim import FlatAdam


# ---------------------------------------------------------------- the terms (pure)
def normalise(v: torch.Tensor, eps: float) -> torch.Tensor:
    """v / max(||v||_2, eps) along the last dim (`F.normalize(v, eps=eps)`): [..., H]."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def transitions(obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor
                ) -> torch.Tensor:
    """x = [s, a, r]: obs [N, O], action [N, A], reward [N] -> [N, O + A + 1]."""
    return torch.cat((obs, action, reward.unsqueeze(-1)), dim=-1)


def set_hypothesis(e: torch.Tensor) -> torch.Tensor:
    """A set's hypothesis, the mean of its normalised encodings (memTD3 `encode` without a
    previous hypothesis; not renormalised, so its norm is at most 1): e [..., N, H] ->
    [..., H]."""
    return e.mean(dim=-2)


def extend(h_set: torch.Tensor, prev: torch.Tensor, eps: float) -> torch.Tensor:
    """A hypothesis extended by a set of new transitions (memTD3 `encode` with `prev_vec`):
    normalise(h_set + sg(prev)), h_set the new set's `set_hypothesis`. [H], [H] -> [H]."""
    return normalise(h_set + prev.detach(), eps)


def subset_indices(offsets: torch.Tensor) -> torch.Tensor:
    """The transitions whose mean encoding is sample i's hypothesis (memTD3
    `sample_encode`): row i of `offsets` [B, m] (ints drawn uniformly from [0, B)) shifted so
    that its smallest entry lands on i, modulo B. Each row is a random multiset of m batch
    rows that contains i itself. -> [B, m] int64."""
    b = offsets.shape[0]
    rows = torch.arange(b, device=offsets.device).unsqueeze(1)
    return (offsets - offsets.min(dim=1, keepdim=True).values + rows) % b


def batch_hypotheses(e: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """Per-sample hypotheses: sample i's is the mean of e over its subset's rows,
    (1/m) sum_j c_ij e_j with c_ij how often row j is in row i's subset. e [B, H] (each
    batch row's normalised encoding), indices [B, m] -> [B, H].

    The authors encode the B x m gathered rows and average them; encoding is row-wise, so
    encoding the B rows once is the same with m times fewer encoder rows, and the counts
    matrix [B, B] times e replaces a [B, m, H] gather (~30x faster on one core)."""
    b, m = indices.shape
    counts = torch.zeros(b, e.shape[0], dtype=e.dtype, device=e.device)
    counts.scatter_add_(1, indices, torch.ones(b, m, dtype=e.dtype, device=e.device))
    return (counts @ e).div_(m)


def denoising_noise(x: torch.Tensor, z: torch.Tensor, scale: float) -> torch.Tensor:
    """The decoder's input noise (memTD3 `decode`): z * (max_n x - min_n x) * scale, each
    feature's range over the set. x, z ~ N(0, 1): [N, D] -> [N, D]."""
    return z * (x.max(dim=0).values - x.min(dim=0).values) * scale


def reconstruction_loss(x: torch.Tensor, x_hat: torch.Tensor) -> torch.Tensor:
    """mean over rows and features of (x - x_hat)^2 (`F.mse_loss`): [N, D], [N, D] -> []."""
    return (x - x_hat).pow(2).mean()


def diversity_loss(h_1: torch.Tensor, h: torch.Tensor, h_0: torch.Tensor) -> torch.Tensor:
    """-(mean_j (h_1 - h_0)_j^2 + mean_j (h - h_0)_j^2), h_0 a constant: minimising it pushes
    the batch's hypotheses away from the prior (memTD3 `train_mem_step`). [H] x 3 -> []."""
    h_0 = h_0.detach()
    return -((h_1 - h_0).pow(2).mean() + (h - h_0).pow(2).mean())


# ---------------------------------------------------------------- networks
class MLP(nn.Module):
    """Linear layers with sigmoid between them (the authors' memory networks):
    [N, in] -> [N, out]. Initialised as `torch.nn.Linear`."""

    def __init__(self, sizes: tuple[int, ...], generator: torch.Generator | None = None):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        for layer in self.layers:
            _uniform_(layer.weight, layer.in_features, generator)
            _uniform_(layer.bias, layer.in_features, generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = torch.sigmoid(layer(x))
        return self.layers[-1](x)


class HypothesisModel(nn.Module):
    """The encoder M: x [N, D] -> [N, H], and the denoising decoder D: [x + noise, h]
    [N, D + H] -> x_hat [N, D] (memTD3 `MemFFW`)."""

    def __init__(self, x_dim: int, hypothesis_dim: int, hidden: tuple[int, ...],
                 noise: float, eps: float, generator: torch.Generator | None = None):
        super().__init__()
        self.noise, self.eps = noise, eps
        self.encoder = MLP((x_dim, *hidden, hypothesis_dim), generator)
        self.decoder = MLP((x_dim + hypothesis_dim, *hidden, x_dim), generator)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Each transition's normalised encoding e = normalise(M(x)): [N, D] -> [N, H]."""
        return normalise(self.encoder(x), self.eps)

    def reconstruction(self, x: torch.Tensor, h: torch.Tensor, z: torch.Tensor
                       ) -> torch.Tensor:
        """The denoising loss of reconstructing x [N, D] from x + noise (z [N, D] ~ N(0, 1))
        and one hypothesis h [H] for the whole set: a 0-d tensor."""
        noisy = x + denoising_noise(x, z, self.noise)
        x_hat = self.decoder(torch.cat((noisy, h.expand(x.shape[0], -1)), dim=-1))
        return reconstruction_loss(x, x_hat)


# ---------------------------------------------------------------- the learner
class ALHAgent(LearnerDefaults):
    """TD3 on [s, h] plus the hypothesis model, its prior h_0 and the acting hypotheses.

    Acting keeps two hypotheses: the evaluation's, reset to h_0 when an evaluation starts
    and extended by each of its transitions (across its episodes, as the authors' code
    does), and, for ALH-a (`alh.variant = "a"`), the training episode's, reset to h_0 at
    each episode start and extended by each transition taken. ALH-g (`"g"`) explores with
    the hypothesis the last evaluation ended with (h_0 before the first). None stands for
    h_0 as it is now. Both go into checkpoints.
    """

    adapts = True  # observe() every transition; begin_evaluation() before evaluations
    native_kernel = "td3"  # its TD3 part (the inner Agent) on upd_update
    action_buffer = None

    def __init__(self, config, obs_dim: int, act_dim: int, seed: int,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        alh = config.alh
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hypothesis_dim = alh.hypothesis_dim
        self.variant = alh.variant
        self.train_every = alh.train_every
        self.subset_size = alh.subset_size
        self.eps = alh.eps
        self.td3 = Agent(config, obs_dim + self.hypothesis_dim, act_dim, seed, self.device)
        init = torch.Generator().manual_seed(seed + 4)
        self.model = HypothesisModel(obs_dim + act_dim + 1, self.hypothesis_dim,
                                     tuple(alh.hidden), alh.noise, alh.eps, init
                                     ).to(self.device)
        self.model_flat = flatten_parameters_(self.model)
        self.model_params = list(self.model.parameters())
        self.model_opt = FlatAdam(self.model_flat, alh.lr)
        self.h0 = torch.zeros(self.hypothesis_dim, device=self.device, requires_grad=True)
        self.h0_opt = FlatAdam(self.h0, alh.lr)
        self.generator = torch.Generator(self.device).manual_seed(seed + 5)
        self.hypothesis: dict[str, torch.Tensor | None] = {"train": None, "eval": None}
        self._episode: list[torch.Tensor] = []  # the current evaluation episode's h, per step
        self._finished: torch.Tensor | None = None  # the last finished one's [T, H]

    @property
    def num_updates(self) -> int:
        return self.td3.num_updates

    # ------------------------------------------------------------------ acting
    def current(self, slot: str) -> torch.Tensor:
        """The acting hypothesis of `slot` ("train" or "eval"): [H], no gradient."""
        h = self.hypothesis[slot]
        return self.h0.detach().clone() if h is None else h

    def _acting_slot(self, exploring: bool) -> str:
        return "train" if exploring and self.variant == "a" else "eval"

    def _with(self, obs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """[s, h] for obs [N, O] and one h [H] or one per row [N, H]: [N, O + H]."""
        return torch.cat((obs, h.expand(obs.shape[0], -1)), dim=-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """pi(obs, h) for obs [O]; with `rng` (exploring), plus TD3's Gaussian noise. h is the
        evaluation's hypothesis, or while exploring the variant's (class docstring)."""
        h = self.current(self._acting_slot(rng is not None))
        o = torch.as_tensor(obs, device=self.device)
        return self.td3.act(torch.cat((o, h)), rng)

    @torch.no_grad()
    def observe(self, obs: np.ndarray, action: np.ndarray, reward: float, last: bool,
                evaluating: bool) -> None:
        """Extends the acting hypothesis by the transition just made (memTD3 `watch`):
        obs [O] (the state acted in), action [A], reward. In training only ALH-a adapts,
        and its hypothesis returns to h_0 after the episode's last step."""
        if not evaluating and self.variant != "a":
            return
        slot = "eval" if evaluating else "train"
        h = self.current(slot)
        if evaluating:
            self._episode.append(h)
        x = transitions(torch.as_tensor(obs, device=self.device).unsqueeze(0),
                        torch.as_tensor(action, device=self.device).unsqueeze(0),
                        torch.tensor([reward], dtype=torch.float32, device=self.device))
        self.hypothesis[slot] = extend(set_hypothesis(self.model.encode(x)), h, self.eps)
        if last and evaluating:
            self._finished, self._episode = torch.stack(self._episode), []
        elif last:
            self.hypothesis["train"] = None

    def begin_evaluation(self) -> None:
        """An evaluation starts from h_0 (memTD3 `forget`)."""
        self.hypothesis["eval"] = None
        self._episode, self._finished = [], None

    @torch.no_grad()
    def actor(self, obs: torch.Tensor) -> torch.Tensor:
        """pi(s, h) for obs [N, O] with h the evaluation's current hypothesis: [N, A]
        (what the retrieval probes draw)."""
        return self.td3.actor(self._with(obs.to(self.device), self.current("eval")))

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Online critics' Q(s, a, h) for obs [N, O], action [N, A] with h the evaluation's
        current hypothesis: [E, N]."""
        return self.td3.q_values(self._with(obs.to(self.device), self.current("eval")),
                                 action)

    @torch.no_grad()
    def episode_q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q(s_t, a_t, h_t) along the evaluation episode that just ended, h_t the hypothesis
        step t acted with: obs [T, O], action [T, A] -> [E, T]."""
        if self._finished is None or self._finished.shape[0] != obs.shape[0]:
            raise ValueError("episode_q_values needs the steps of the evaluation episode that "
                             "just ended")
        return self.td3.q_values(self._with(obs.to(self.device), self._finished), action)

    # ------------------------------------------------------------------ learning
    def memory_step(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One Adam step of the encoder/decoder, then one of h_0 (memTD3 `train_mem_step`) on
        the batch's transitions; returns the detached losses."""
        x = transitions(batch.obs, batch.action, batch.reward)  # [B, D]
        b, g, h0 = x.shape[0], self.generator, self.h0
        split = int(torch.randint(1, b - 1, (1,), generator=g, device=self.device))
        e = self.model.encode(x)  # row-wise, so one pass serves o_1 and o_2
        h_1 = set_hypothesis(e[:split])
        h = extend(set_hypothesis(e[split:]), h_1, self.eps)
        z_1 = torch.randn(split, x.shape[1], generator=g, device=self.device)
        loss_h_1 = self.model.reconstruction(x[:split], h_1, z_1)
        z = torch.randn(x.shape, generator=g, device=self.device)
        loss_h = self.model.reconstruction(x, h, z)
        diversity = diversity_loss(h_1, h, h0)
        loss = loss_h_1 + loss_h + diversity  # the encoder/decoder objective
        self.model_opt.step(flat_grad(loss, self.model_params))
        z_0 = torch.randn(x.shape, generator=g, device=self.device)
        loss_h0 = self.model.reconstruction(x, h0, z_0)  # with the decoder just stepped
        self.h0_opt.step(torch.autograd.grad(loss_h0, h0)[0])
        return {mk.ALH_MEMORY_LOSS: loss.detach(), mk.ALH_RECON_H1: loss_h_1.detach(),
                mk.ALH_RECON_H: loss_h.detach(),
                mk.ALH_DIVERSITY: diversity.detach(),
                mk.ALH_RECON_H0: loss_h0.detach()}

    @torch.no_grad()
    def batch_hypotheses(self, batch: Batch) -> torch.Tensor:
        """Each sample's hypothesis from a random subset of the batch containing it: [B, H]."""
        x = transitions(batch.obs, batch.action, batch.reward)
        b = x.shape[0]
        offsets = torch.randint(0, b, (b, self.subset_size), generator=self.generator,
                                device=self.device)
        return batch_hypotheses(self.model.encode(x), subset_indices(offsets))

    def update(self, batch: Batch, want_metrics: bool = False) -> dict[str, torch.Tensor] | None:
        """One ALH update (module docstring); detached scalar metrics if asked. The memory
        losses are in the metrics of the updates that made a memory step."""
        memory = None
        if (self.num_updates + 1) % self.train_every == 0:
            memory = self.memory_step(batch)
        h = self.batch_hypotheses(batch)
        augmented = Batch(obs=self._with(batch.obs, h), action=batch.action,
                          reward=batch.reward, discount=batch.discount,
                          next_obs=self._with(batch.next_obs, h))
        metrics = self.td3.update(augmented, want_metrics)
        if metrics is None:
            return None
        metrics.update(memory or {})
        with torch.no_grad():
            metrics[mk.ALH_HYPOTHESIS_NORM] = h.norm(dim=-1).mean()
            metrics[mk.ALH_H0_NORM] = self.h0.detach().norm()
        return metrics

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """TD3's state (its keys, so the tools read the actor and critics as for TD3) plus
        ALH's under "alh"."""
        return {**self.td3.state_dict(), "alh": {
            "model": self.model_flat.clone(), "model_opt": self.model_opt.state_dict(),
            "h0": self.h0.detach().clone(), "h0_opt": self.h0_opt.state_dict(),
            "generator": self.generator.get_state(),
            "hypothesis": {k: None if v is None else v.clone()
                           for k, v in self.hypothesis.items()}}}

    def load_state_dict(self, state: dict) -> None:
        s = state["alh"]
        if s["model"].shape != self.model_flat.shape or s["h0"].shape != self.h0.shape:
            raise ValueError(f"checkpoint's hypothesis model has {s['model'].numel()} "
                             f"parameters and h_0 {s['h0'].numel()}, the config builds "
                             f"{self.model_flat.numel()} and {self.h0.numel()}")
        self.td3.load_state_dict(state)
        with torch.no_grad():
            self.model_flat.copy_(s["model"])
            self.h0.copy_(s["h0"])
        self.model_opt.load_state_dict(s["model_opt"])
        self.h0_opt.load_state_dict(s["h0_opt"])
        self.generator.set_state(s["generator"])
        self.hypothesis = {k: None if v is None else v.to(self.device)
                           for k, v in s["hypothesis"].items()}

    def parameters_finite(self) -> bool:
        """Whether all online weights, the hypothesis model and h_0 are finite (a host sync)."""
        return bool(self.td3.parameters_finite() and torch.isfinite(self.model_flat).all()
                    and torch.isfinite(self.h0).all())
