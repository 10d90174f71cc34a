"""Soft Actor-Critic with a learned temperature (Haarnoja et al. 2018, arXiv:1812.05905).

One `update(batch)`:
  1. critic step on the soft TD error (Eq. 5): y = r + gamma d (min_i Q'_i(s', a') -
     alpha log pi(a'|s')), a' ~ pi(.|s') from the current policy;
  2. every d-th update (d = 1: the paper), actor step on alpha log pi(a|s) - min_i Q_i(s, a)
     (Eq. 7, reparameterised), then the temperature step on Eq. 18 with the same samples'
     log-probabilities, driving the entropy towards H_target = -|A|;
  3. Polyak averaging of the target critics (every update; SAC has no target actor).

The same pieces as TD3 (`ira/agent.py`): `EnsembleCritic` (twin critics as one batched
network), flat parameter vectors with `FlatAdam`, the replay buffer, the loop, evaluation,
checkpoints and sinks. Evaluation acts with the mean action tanh(mean(s)). Nothing here
calls `.item()`: metrics come back as 0-d tensors and only when asked for.

`agent.backend = "native"` runs the same update in ira/_update.c (`upd_sac_update`, through
ira/native_update.py) on this agent's own tensors: the Gaussian draws still come from
`self.generator` in the same order, so metrics, checkpoints and the random stream do not
depend on the backend (results agree to float rounding, tests/test_native_sac.py).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ira import losses
from ira import metric_keys as mk
from ira import native_update as nu
from ira.algorithms import LearnerDefaults
from ira.buffers import Batch
from ira.networks import EnsembleCritic, SquashedGaussianActor, flat_grad, flatten_parameters_
from ira.optim import FlatAdam

# The update's losses and means, one table for both update paths: the key, the native
# kernel's slot for it (native_update.M_*) and the part of the update that logs it (None:
# every update; "twin": two or more critics; "actor": the updates with the actor step).
METRICS = (
    (mk.TRAIN_CRITIC_LOSS, nu.M_CRITIC, None),
    (mk.TRAIN_Q1, nu.M_Q1, None),
    (mk.TRAIN_TARGET_Q, nu.M_Y, None),
    (mk.TRAIN_ALPHA, nu.M_ALPHA, None),
    (mk.TRAIN_Q2, nu.M_Q2, "twin"),
    (mk.TRAIN_ACTOR_LOSS, nu.M_ACTOR, "actor"),
    (mk.TRAIN_TEMPERATURE_LOSS, nu.M_TEMPERATURE, "actor"),
    (mk.TRAIN_ENTROPY, nu.M_ENTROPY, "actor"),  # -mean log pi: a one-sample estimate
)


class SACAgent(LearnerDefaults):
    native_kernel = "sac"  # ira/_update.c's upd_sac_update (MBPOAgent too)
    action_buffer = None

    def __init__(self, config, obs_dim: int, act_dim: int, seed: int,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        agent, sac = config.agent, config.sac
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.gamma = agent.discount
        self.tau = agent.tau
        self.policy_delay = agent.policy_delay
        hidden = tuple(agent.hidden)
        init = torch.Generator().manual_seed(seed)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden, sac.log_std_min,
                                           sac.log_std_max, init).to(self.device)
        self.critic = EnsembleCritic(obs_dim, act_dim, agent.num_critics, hidden,
                                     init).to(self.device)
        self.critic_target = EnsembleCritic(obs_dim, act_dim, agent.num_critics,
                                            hidden).to(self.device)
        self.actor_flat = flatten_parameters_(self.actor)
        self.critic_flat = flatten_parameters_(self.critic)
        self.critic_target_flat = flatten_parameters_(self.critic_target)
        self.critic_target_flat.copy_(self.critic_flat)
        for p in self.critic_target.parameters():
            p.requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.actor_opt = FlatAdam(self.actor_flat, agent.actor_lr)
        self.critic_opt = FlatAdam(self.critic_flat, agent.critic_lr)
        # The temperature as log(alpha), a one-element leaf with its own Adam.
        self.log_alpha = torch.tensor([math.log(sac.init_temperature)], device=self.device,
                                      requires_grad=True)
        self.alpha_opt = FlatAdam(self.log_alpha, sac.temperature_lr)
        self.target_entropy = (-float(act_dim) if sac.target_entropy is None
                               else float(sac.target_entropy))
        self.generator = torch.Generator(self.device).manual_seed(seed + 1)
        self.num_updates = 0
        self.batch_size = agent.batch_size
        self.backend = agent.backend
        self.precision = agent.precision  # fp32 | bf16 (bf16: native only, validated)
        self._native = nu.from_config(self, agent)  # None for the torch backend

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """tanh(mean(obs)) for obs [obs_dim]; with `rng`, a sample tanh(mean + std * eps)
        with eps ~ N(0, I) drawn from `rng` (the loop's generator, which checkpoints save)."""
        eps = None if rng is None else rng.standard_normal(self.act_dim).astype(np.float32)
        if self.device.type == "cpu":
            return self.actor.act_one(obs, eps)  # numpy: no autograd, no torch dispatch
        with torch.no_grad():
            o = torch.as_tensor(obs, device=self.device).unsqueeze(0)
            mean, log_std = self.actor.distribution(o)
            u = mean[0]
            if eps is not None:
                u = u + torch.exp(log_std[0]) * torch.from_numpy(eps).to(self.device)
            return torch.tanh(u).cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Online critics' (soft) Q for obs [N, O], action [N, A]: [E, N]."""
        return self.critic(obs.to(self.device), action.to(self.device))

    @property
    def alpha(self) -> torch.Tensor:
        """The temperature, 0-d (detached)."""
        return self.log_alpha.detach().exp()[0]

    # ------------------------------------------------------------------ learning
    def update(self, batch: Batch, want_metrics: bool = False) -> dict[str, torch.Tensor] | None:
        """One gradient update on `batch`; returns detached scalar metrics if asked."""
        if self._native is not None:
            return self._update_native(batch, want_metrics)
        obs, action = batch.obs, batch.action
        alpha = self.alpha  # this update's temperature (its own step comes last)

        # ---- critic step: soft TD error (Eq. 5).
        with torch.no_grad():
            noise = torch.randn(action.shape, generator=self.generator, device=self.device)
            next_action, next_log_prob = self.actor.sample(batch.next_obs, noise)
            next_q = self.critic_target(batch.next_obs, next_action)
            target = losses.sac_td_target(batch.reward, batch.discount, next_q, next_log_prob,
                                          alpha, self.gamma)
        q = self.critic(obs, action)
        critic_loss = losses.critic_td_loss(q, target)
        self.critic_opt.step(flat_grad(critic_loss, self.critic_params))

        # ---- actor and temperature steps (every d-th update): Eq. 7 and Eq. 18.
        actor_loss = temperature_loss = log_prob = None
        if (self.num_updates + 1) % self.policy_delay == 0:
            noise = torch.randn(action.shape, generator=self.generator, device=self.device)
            pi, log_prob = self.actor.sample(obs, noise)
            actor_loss = losses.sac_actor_loss(self.critic(obs, pi), log_prob, alpha)
            self.actor_opt.step(flat_grad(actor_loss, self.actor_params))
            temperature_loss = losses.sac_temperature_loss(self.log_alpha, log_prob,
                                                           self.target_entropy)
            self.alpha_opt.step(flat_grad(temperature_loss, [self.log_alpha]))
        with torch.no_grad():
            self.critic_target_flat.lerp_(self.critic_flat, self.tau)
        self.num_updates += 1

        if not want_metrics:
            return None
        with torch.no_grad():
            values = {nu.M_CRITIC: critic_loss.detach(), nu.M_Q1: q[0].mean(),
                      nu.M_Y: target.mean(), nu.M_ALPHA: alpha}
            if q.shape[0] > 1:
                values[nu.M_Q2] = q[1].mean()
            if actor_loss is not None:
                values[nu.M_ACTOR] = actor_loss.detach()
                values[nu.M_TEMPERATURE] = temperature_loss.detach()
                values[nu.M_ENTROPY] = -log_prob.detach().mean()
        return mk.from_slots(METRICS, values, self._logged_parts(actor_loss is not None))

    def _logged_parts(self, update_actor: bool) -> set[str]:
        """The parts of this update whose METRICS entries are logged."""
        return ({"twin"} if self.critic.num_members > 1 else set()) | (
            {"actor"} if update_actor else set())

    def _update_native(self, batch: Batch, want_metrics: bool
                       ) -> dict[str, torch.Tensor] | None:
        """The same update as above through ira/_update.c (agent.backend = "native"); the
        draws come from the generator in the same order (a' first, then the actor step's)."""
        update_actor = (self.num_updates + 1) % self.policy_delay == 0
        shape = batch.action.shape
        noise = torch.randn(shape, generator=self.generator, device=self.device)
        actor_noise = (torch.randn(shape, generator=self.generator, device=self.device)
                       if update_actor else None)
        values = self._native.update_sac(batch, noise, actor_noise)
        self.num_updates += 1
        if not want_metrics:
            return None
        return mk.from_slots(METRICS, values.clone(), self._logged_parts(update_actor))

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "actor": self.actor_flat.clone(), "critic": self.critic_flat.clone(),
            "critic_target": self.critic_target_flat.clone(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "generator": self.generator.get_state(), "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "critic_target"):
            flat = getattr(self, f"{name}_flat")
            if state[name].shape != flat.shape:
                raise ValueError(f"checkpoint {name} has {state[name].numel()} parameters, the "
                                 f"config builds {flat.numel()}")
            flat.copy_(state[name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])

    def parameters_finite(self) -> bool:
        """Whether all online weights and the temperature are finite (a host sync)."""
        return bool(torch.isfinite(self.actor_flat).all() and
                    torch.isfinite(self.critic_flat).all() and
                    torch.isfinite(self.log_alpha).all())
