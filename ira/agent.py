"""The learner: TD3 / DDPG, with IRA's terms (and NNTD3's, PEER's) switched by the config.

One `update(batch)` is, for IRA (paper Algorithm 1):
  1. pi(s) with the current actor (kept with its graph for the actor step below);
  2. retrieve the k nearest explored actions to pi(s) (Eq. 5-6), rank them by
     min_i Q'_i(s, a) in one batched target-critic pass (Eq. 7): a_opt, a_sub;
  3. critic step on the TD error (Eq. 10) + RDE (Eq. 9) (or InfoNCE, or PEER);
  4. every d-th update (d = 1 for IRA: IPU), actor step on -Q1(s, pi(s)) + GAG (Eq. 12),
     then Polyak-average the targets.
TD3 is the same path with steps 2 and the extra terms off; DDPG uses one critic, no
target smoothing and d = 1. Nothing here calls `.item()`: metrics come back as detached
0-d tensors and only when asked for, so the hot path never waits on the device.
"""

from __future__ import annotations

import numpy as np
import torch

from ira import configlib, losses
from ira import metric_keys as mk
from ira import native_update as nu
from ira.algorithms import LearnerDefaults
from ira.buffers import ActionBuffer, Batch
from ira.networks import Actor, EnsembleCritic, flat_grad, flatten_parameters_
from ira.optim import FlatAdam

# The update's losses and batch means, one table for both update paths: the key, the
# native kernel's slot for it (native_update.M_*) and the part of the update that logs it
# (None: every update; Agent._logged_parts). The PyTorch update fills the same slots.
METRICS = (
    (mk.TRAIN_CRITIC_LOSS, nu.M_CRITIC, None),
    (mk.TRAIN_TD_LOSS, nu.M_TD, None),
    (mk.TRAIN_Q1, nu.M_Q1, None),
    (mk.TRAIN_TARGET_Q, nu.M_Y, None),
    (mk.TRAIN_Q2, nu.M_Q2, "twin"),
    (mk.TRAIN_RDE_LOSS, nu.M_RDE, "rde"),
    (mk.TRAIN_INFONCE_LOSS, nu.M_RDE, "infonce"),  # the PyTorch update's only
    (mk.TRAIN_PEER_LOSS, nu.M_RDE, "peer"),
    (mk.TRAIN_ACTOR_LOSS, nu.M_ACTOR, "actor"),
    (mk.TRAIN_GAG_LOSS, nu.M_GAG, "gag"),
)


class Agent(LearnerDefaults):
    native_kernel = "td3"  # ira/_update.c's upd_update

    def __init__(self, config, obs_dim: int, act_dim: int, seed: int,
                 device: torch.device | str = "cpu",
                 action_buffer: ActionBuffer | None = None, index=None):
        self.device = torch.device(device)
        self.spec = configlib.spec_of(config)
        agent = config.agent
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.batch_size = agent.batch_size
        self.gamma = agent.discount
        self.tau = agent.tau
        self.policy_delay = agent.policy_delay
        self.target_noise = agent.target_noise
        self.target_noise_clip = agent.target_noise_clip
        self.exploration_noise = agent.exploration_noise

        init = torch.Generator().manual_seed(seed)
        hidden = tuple(agent.hidden)
        num_critics = agent.num_critics
        self.actor = Actor(obs_dim, act_dim, hidden, init).to(self.device)
        self.critic = EnsembleCritic(obs_dim, act_dim, num_critics, hidden, init).to(self.device)
        self.actor_target = Actor(obs_dim, act_dim, hidden).to(self.device)
        self.critic_target = EnsembleCritic(obs_dim, act_dim, num_critics, hidden).to(self.device)
        self.actor_flat = flatten_parameters_(self.actor)
        self.critic_flat = flatten_parameters_(self.critic)
        self.actor_target_flat = flatten_parameters_(self.actor_target)
        self.critic_target_flat = flatten_parameters_(self.critic_target)
        self.actor_target_flat.copy_(self.actor_flat)
        self.critic_target_flat.copy_(self.critic_flat)
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.actor_opt = FlatAdam(self.actor_flat, agent.actor_lr)
        self.critic_opt = FlatAdam(self.critic_flat, agent.critic_lr)
        self.generator = torch.Generator(self.device).manual_seed(seed + 1)
        self.num_updates = 0

        ira = config.ira
        self.uses_retrieval = self.spec.retrieval
        self.anchor = self.spec.anchor
        self.k = ira.k if self.anchor == "best_of_k" else 1
        self.representation = ira.representation if self.anchor == "best_of_k" else "none"
        self.alpha = ira.alpha
        self.temperature = ira.infonce_temperature
        self.rde_action = ira.rde_action
        self.gag_reduction = ira.gag_reduction
        self.gag_scale = ira.gag_scale if self.anchor != "none" else "none"
        self.warmup_updates = ira.warmup_updates
        self.buffer_fill = ira.buffer_fill
        self.mu_args = dict(start=ira.mu_start, end=ira.mu_end, horizon=ira.mu_decay_steps,
                            shape=ira.mu_schedule, stages=ira.mu_stages,
                            interval=ira.mu_interval, rate=ira.mu_rate)
        self.peer_beta = config.peer.beta if self.spec.peer else 0.0
        self.action_buffer = action_buffer
        self.index = index
        if self.uses_retrieval and (action_buffer is None or index is None):
            raise ValueError(f"{config.algorithm} needs an action buffer and a retrieval index")
        self.backend = agent.backend
        self.precision = agent.precision  # fp32 | bf16 (bf16: native only, validated)
        self._native = nu.from_config(self, agent)  # None for the torch backend

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """pi(obs) for obs [obs_dim]; with `rng`, plus N(0, sigma) exploration, clipped."""
        if self.device.type == "cpu":
            action = self.actor.act_one(obs)  # numpy: no autograd, no torch dispatch
        else:
            with torch.no_grad():
                o = torch.as_tensor(obs, device=self.device).unsqueeze(0)
                action = self.actor(o)[0].cpu().numpy().astype(np.float32)
        if rng is not None:
            noise = rng.normal(0.0, self.exploration_noise, size=action.shape)
            action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
        return action

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Online critics' Q for obs [N, O], action [N, A]: [E, N]."""
        return self.critic(obs.to(self.device), action.to(self.device))

    def mu(self, step: int | None = None) -> float:
        return losses.mu_schedule(self.num_updates if step is None else step, **self.mu_args)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def retrieve(self, obs: torch.Tensor, pi: torch.Tensor) -> dict[str, torch.Tensor]:
        """Neighbours of pi(s) in the explored-action buffer, ranked by the target critics.

        obs [B, O], pi [B, A] -> dict with neighbours [B, K, A], distances [B, K],
        target_q [B, K] (min over critics; only when K > 1), opt / sub [B] (indices into K),
        a_opt [B, A], a_sub [B, A], phi_neighbours [E, B, K, H] (target features).
        """
        res = self.index.search(pi, self.k)
        neighbours = self.index.gather(res.slots).to(self.device)  # [B, K, A]
        out = {"neighbours": neighbours, "distances": res.distances}
        if self.k == 1:  # NNTD3: the single nearest action is the anchor, no ranking
            out["a_opt"] = neighbours[:, 0]
            return out
        b, k, a = neighbours.shape
        obs_k = obs.unsqueeze(1).expand(b, k, obs.shape[1]).reshape(b * k, -1)
        q, phi = self.critic_target.features(obs_k, neighbours.reshape(b * k, a))
        target_q = q.min(dim=0).values.view(b, k)  # Eq. 7
        opt, sub = losses.rank_neighbours(target_q)
        rows = torch.arange(b, device=self.device)
        phi = phi.view(phi.shape[0], b, k, -1)
        out.update(target_q=target_q, opt=opt, sub=sub, a_opt=neighbours[rows, opt],
                   a_sub=neighbours[rows, sub], phi_neighbours=phi,
                   phi_sub=phi[:, rows, sub])
        return out

    def update(self, batch: Batch, want_metrics: bool = False) -> dict[str, torch.Tensor] | None:
        """One gradient update on `batch`; returns detached scalar metrics if asked."""
        obs, action = batch.obs, batch.action
        update_actor = (self.num_updates + 1) % self.policy_delay == 0
        guided = (self.uses_retrieval and self.num_updates >= self.warmup_updates
                  and self.action_buffer.size > self.k)
        if self.uses_retrieval and self.buffer_fill == "minibatch":
            self.action_buffer.add(action)  # the authors' code fills A with batch actions
        if self._native is not None:
            return self._update_native(batch, update_actor, guided, want_metrics)
        need_pi = update_actor or guided
        pi = self.actor(obs) if need_pi else None  # reused by the actor step below
        retrieved = self.retrieve(obs, pi.detach()) if guided else None

        # ---- critic step: TD error (Eq. 10) plus the representation term.
        with torch.no_grad():
            noise = torch.randn(action.shape, generator=self.generator, device=self.device)
            next_action = losses.smoothed_target_action(
                self.actor_target(batch.next_obs), noise, self.target_noise,
                self.target_noise_clip)
            next_q, next_phi = self.critic_target.features(batch.next_obs, next_action)
            target = losses.td_target(batch.reward, batch.discount, next_q, self.gamma)

        rep = self.representation if guided else "none"
        at_policy = rep != "none" and self.rde_action == "policy"
        if at_policy:  # one pass over [(s, a); (s, pi(s))] instead of two
            q_all, phi_all = self.critic.features(torch.cat((obs, obs)),
                                                  torch.cat((action, pi.detach())))
            q, phi_rep = q_all[:, :obs.shape[0]], phi_all[:, obs.shape[0]:]
        else:
            q, phi_sa = self.critic.features(obs, action)
            phi_rep = phi_sa
        td = losses.critic_td_loss(q, target)
        extra = torch.zeros((), device=self.device)
        if rep == "rde":
            extra = losses.rde_loss(phi_rep, retrieved["phi_sub"], self.alpha)
        elif rep == "infonce":
            extra = losses.infonce_loss(phi_rep, retrieved["phi_neighbours"],
                                        retrieved["opt"], self.alpha, self.temperature)
        elif self.peer_beta > 0:
            extra = losses.peer_loss(phi_sa, next_phi, self.peer_beta)
        critic_loss = td + extra
        self.critic_opt.step(flat_grad(critic_loss, self.critic_params))

        # ---- actor step (every d-th update): -Q1 (Eq. 2) plus GAG (Eq. 12 / Eq. 13), the
        # two terms weighed as `ira.gag_scale` says (none: the paper's mu alone).
        actor_loss = gag = None
        mu = self.mu() if guided else 0.0
        q_weight, gag_weight, dq_da = 1.0, mu, None
        if update_actor:
            q1 = self.critic.q1(obs, pi)
            if self.gag_scale == "grad" or (guided and want_metrics):
                dq_da = self._dq_da(obs, pi)
            if self.gag_scale == "q":
                q_weight = losses.q_scale(q1)
            elif self.gag_scale == "grad":
                q_weight = losses.q_grad_scale(dq_da)
            actor_loss = losses.actor_q_loss(q1, q_weight)
            if guided:
                gag = losses.gag_penalty(pi, retrieved["a_opt"], gag_weight,
                                         self.gag_reduction)
                actor_loss = actor_loss + gag
            self.actor_opt.step(flat_grad(actor_loss, self.actor_params))
            with torch.no_grad():
                self.actor_target_flat.lerp_(self.actor_flat, self.tau)
                self.critic_target_flat.lerp_(self.critic_flat, self.tau)
        self.num_updates += 1

        if not want_metrics:
            return None
        with torch.no_grad():
            values = {nu.M_CRITIC: critic_loss.detach(), nu.M_TD: td.detach(),
                      nu.M_Q1: q[0].mean(), nu.M_Y: target.mean(), nu.M_RDE: extra.detach()}
            if q.shape[0] > 1:
                values[nu.M_Q2] = q[1].mean()
            if actor_loss is not None:
                values[nu.M_ACTOR] = actor_loss.detach()
            if gag is not None:
                values[nu.M_GAG] = gag.detach()
            m = self._metrics(values, guided, update_actor, mu)
            if retrieved is not None:
                m.update(self._retrieval_metrics(pi.detach(), retrieved["distances"],
                                                 retrieved["a_opt"], retrieved.get("target_q"),
                                                 retrieved.get("opt")))
            if dq_da is not None and retrieved is not None:
                m.update(self._gag_metrics(obs, pi.detach(), retrieved["a_opt"], dq_da,
                                           gag_weight, q_weight, retrieved.get("target_q")))
            m.update(self._activity_metrics(obs))
        return m

    def _logged_parts(self, guided: bool, update_actor: bool) -> set[str]:
        """The parts of this update whose METRICS entries are logged."""
        parts = {"twin"} if self.critic.num_members > 1 else set()
        representation = self.representation if guided else "none"
        if representation in ("rde", "infonce"):
            parts.add(representation)
        elif self.peer_beta > 0:
            parts.add("peer")
        if update_actor:
            parts.update(("actor", "gag") if guided else ("actor",))
        return parts

    def _metrics(self, values, guided: bool, update_actor: bool, mu: float
                 ) -> dict[str, torch.Tensor]:
        """METRICS' entries for this update from `values` (slot -> 0-d tensor: the PyTorch
        update's dict or the kernel's metrics vector), and mu where the learner retrieves."""
        m = mk.from_slots(METRICS, values, self._logged_parts(guided, update_actor))
        if self.uses_retrieval:
            m[mk.TRAIN_MU] = torch.tensor(mu)
        return m

    @torch.no_grad()
    def _activity_metrics(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Q1's last hidden layer at (s, pi(s)) after the update, obs [B, O]
        (`losses.unit_activity`): a critic going silent starves the actor of gradient."""
        phi = self.critic.q1_features(obs, self.actor(obs))[1]             # [B, H]
        d = losses.unit_activity(phi)
        return {mk.TRAIN_Q1_ACTIVE_UNITS: d["active_units"],
                mk.TRAIN_Q1_SILENT_STATES: d["silent_states"]}

    def _dq_da(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """dQ_1(s, a)/da at `action` for each state: obs [B, O], action [B, A] -> [B, A]."""
        with torch.enable_grad():
            a = action.detach().requires_grad_(True)
            return torch.autograd.grad(self.critic.q1(obs, a).sum(), a)[0]

    @torch.no_grad()
    def _gag_metrics(self, obs: torch.Tensor, pi: torch.Tensor, a_opt: torch.Tensor,
                     dq_da: torch.Tensor, gag_weight, q_weight,
                     target_q: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """GAG against the policy gradient on this batch (`losses.gag_diagnostics`), and the
        target-Q gain of a_opt over pi(s): min_i Q'_i(s, a_opt) - min_i Q'_i(s, pi(s)).
        obs [B, O], pi, a_opt, dq_da [B, A], target_q [B, K] (None without ranking)."""
        m = {mk.IRA_GAG_WEIGHT: torch.as_tensor(gag_weight, dtype=torch.float32).detach(),
             mk.IRA_Q_WEIGHT: torch.as_tensor(q_weight, dtype=torch.float32).detach()}
        if float(gag_weight) != 0.0:  # without GAG's pull its ratio and cosine are undefined
            d = losses.gag_diagnostics(dq_da, pi, a_opt, gag_weight, q_weight,
                                       self.gag_reduction)
            m.update({mk.IRA_GAG_GRAD_RATIO: d["grad_ratio"], mk.IRA_GAG_COSINE: d["cosine"]})
        if target_q is not None:
            q_pi = self.critic_target(obs, pi).min(dim=0).values
            m[mk.IRA_OPT_GAIN] = (target_q.max(dim=1).values - q_pi).mean()
        return m

    @staticmethod
    def _retrieval_metrics(pi: torch.Tensor, distances: torch.Tensor, a_opt: torch.Tensor,
                           target_q: torch.Tensor | None, opt: torch.Tensor | None
                           ) -> dict[str, torch.Tensor]:
        """IRA's per-update metrics: pi, a_opt [B, A]; distances [B, K]; target_q [B, K] and
        opt [B] when the neighbours were ranked (None for NNTD3)."""
        m = {mk.IRA_DISTANCE_MEAN: distances.mean(),
             mk.IRA_DISTANCE_KTH: distances[:, -1].mean(),
             mk.IRA_PI_MINUS_OPT: (pi - a_opt).abs().mean()}
        if target_q is not None:
            m[mk.IRA_NEIGHBOUR_Q_MEAN] = target_q.mean()
            m[mk.IRA_NEIGHBOUR_Q_SPREAD] = (target_q.max(1).values - target_q.min(1).values).mean()
            m[mk.IRA_OPT_IS_NEAREST] = (opt == 0).float().mean()
        return m

    def _update_native(self, batch: Batch, update_actor: bool, guided: bool,
                       want_metrics: bool) -> dict[str, torch.Tensor] | None:
        """The same update as above through ira/_update.c (agent.backend = "native")."""
        neighbours = res = None
        if guided:
            pi = self._native.policy(batch.obs)
            res = self.index.search(pi, self.k)
            neighbours = self.index.gather(res.slots)
        noise = torch.randn(batch.action.shape, generator=self.generator, device=self.device)
        mu = self.mu() if guided else 0.0
        values = self._native.update(batch, noise, update_actor, neighbours, mu)
        self.num_updates += 1
        if not want_metrics:
            return None
        v = values.clone()
        m = self._metrics(v, guided, update_actor, mu)
        if guided:
            ranked = self.k > 1
            target_q = self._native.target_q if ranked else None
            m.update(self._retrieval_metrics(
                self._native.pi, res.distances, self._native.a_opt, target_q,
                self._native.opt if ranked else None))
            if update_actor:  # the critic is the one the actor step used (it came first)
                pi = self._native.pi.clone()
                m.update(self._gag_metrics(batch.obs, pi, self._native.a_opt,
                                           self._dq_da(batch.obs, pi), v[nu.M_GAGW],
                                           v[nu.M_QW], target_q))
        m.update(self._activity_metrics(batch.obs))
        return m

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "actor": self.actor_flat.clone(), "critic": self.critic_flat.clone(),
            "actor_target": self.actor_target_flat.clone(),
            "critic_target": self.critic_target_flat.clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "generator": self.generator.get_state(), "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target"):
            flat = getattr(self, f"{name}_flat")
            if state[name].shape != flat.shape:
                raise ValueError(f"checkpoint {name} has {state[name].numel()} parameters, the "
                                 f"config builds {flat.numel()}")
            flat.copy_(state[name])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])

    def parameters_finite(self) -> bool:
        """Whether all online weights are finite (a host sync: call at a cadence)."""
        return bool(torch.isfinite(self.actor_flat).all() and
                    torch.isfinite(self.critic_flat).all())
