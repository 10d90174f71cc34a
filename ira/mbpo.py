"""MBPO (Janner et al. 2019, "When to Trust Your Model: Model-Based Policy Optimization",
arXiv:1906.08253) on this project's SAC, as the authors' public code (jannerm/mbpo) runs it.

Every `mbpo.model_train_freq` policy steps after the random start (`MBPOTrainer._learn`):
  1. fit the dynamics ensemble (`EnsembleDynamics.fit`) on the whole replay buffer: inputs
     x = [s, a], targets y = [r, s' - s]; a random held-out split (20 %, at most 5000), input
     normalisation fitted on the training part, each member on its own bootstrap of it,
     minibatches of 256, Adam on the Gaussian NLL + weight decay + the log-variance bound
     term (`losses.gaussian_nll`, ...), and early stopping on the held-out MSE: each member
     keeps its best weights (a > 1 % improvement), training stops after
     `max_epochs_since_update` + 1 epochs in which no member improved, the best weights are
     restored, and the `num_elites` members with the lowest held-out MSE are the elites;
  2. branch `mbpo.rollout_batch_size` rollouts from states drawn uniformly from the replay
     buffer (`MBPOAgent.branch`): k steps (the rollout-length schedule, `rollout_length`) of
     the current SAC policy's samples through the model, each transition drawn from one
     elite chosen at random per row, y ~ N(mean, var); all k steps go into the model buffer,
     a FIFO that holds `model_retain_epochs` epochs of rollouts;
then (every policy step) `updates_per_step` SAC updates (`SACAgent.update`, reused as it
is) on batches of int(batch_size * real_ratio) real and the rest model transitions.

DMC tasks never terminate (`ira/envs.py`: the discount is 1 at every step; only lqr's
episodes end early, and MBPO refuses lqr), so model transitions carry discount 1 and there
is no termination function. All of MBPO's randomness (the split, the bootstraps, the
shuffles, the start states, the elites, the model's and the policy's noise) comes from the
model's own CPU generator and the model buffer's, both in checkpoints, so a resumed run is
bit-identical. Shapes: E members, N rows, O obs dims, A action dims, D = 1 + O outputs.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ira import losses
from ira import metric_keys as mk
from ira.buffers import Batch, ReplayBuffer, check_fits
from ira.loop import NonFiniteError, Trainer
from ira.networks import flat_grad, flatten_parameters_
from ira.optim import FlatAdam
from ira.sac import SACAgent

# PETS' and MBPO's initial log-variance bounds (bnn.py: max 0.5, min -10, both learnt).
INIT_MAX_LOG_VAR, INIT_MIN_LOG_VAR = 0.5, -10.0
# A member's held-out MSE must fall by more than this fraction to count (bnn.py's 0.01).
IMPROVEMENT = 0.01


def rollout_length(epoch: int, schedule: tuple[int, int, int, int]) -> int:
    """MBPO's linear rollout-length schedule: k = min_len up to `min_epoch`, then linear in
    the epoch to max_len at `max_epoch`, truncated to an int (mbpo.py's _set_rollout_length).
    schedule = (min_epoch, max_epoch, min_len, max_len); epochs count `mbpo.epoch_length`
    policy steps since the random start."""
    min_epoch, max_epoch, min_len, max_len = schedule
    if epoch <= min_epoch:
        return int(min_len)
    dx = min((epoch - min_epoch) / (max_epoch - min_epoch), 1.0)
    return int(dx * (max_len - min_len) + min_len)


def model_buffer_capacity(length: int, m) -> int:
    """Transitions the model buffer keeps at rollout length k: `model_retain_epochs` epochs
    of rollouts, k x rollout_batch_size x (epoch_length / model_train_freq) per epoch
    (mbpo.py's _reallocate_model_pool)."""
    per_epoch = m.rollout_batch_size * m.epoch_length / m.model_train_freq
    return m.model_retain_epochs * int(length * per_epoch)


class GaussianEnsemble(nn.Module):
    """E probabilistic MLPs (PETS' "PE") with stacked weights [E, in, out], evaluated as one
    network (`baddbmm`, as `EnsembleCritic`).

    x [.., in] is normalised by the mean/std of the last fit's training inputs (buffers),
    goes through swish (SiLU) hidden layers, and the last layer gives the mean and the raw
    log-variance of y [.., D]; the log-variance is soft-bounded by the learnt
    `min_log_var` / `max_log_var` [D], shared by the members (as bnn.py). Initialisation as
    MBPO's fc.py: weights from a normal with std 1 / (2 sqrt(fan_in)) truncated at 2 std,
    biases 0.
    """

    def __init__(self, in_dim: int, out_dim: int, num_members: int, hidden: tuple[int, ...],
                 generator: torch.Generator | None = None):
        super().__init__()
        self.num_members, self.out_dim = num_members, out_dim
        sizes = (in_dim, *hidden, 2 * out_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(num_members, fan_in, fan_out)
            std = 1.0 / (2.0 * math.sqrt(fan_in))
            nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(num_members, 1, fan_out)))
        self.max_log_var = nn.Parameter(torch.full((out_dim,), INIT_MAX_LOG_VAR))
        self.min_log_var = nn.Parameter(torch.full((out_dim,), INIT_MIN_LOG_VAR))
        self.register_buffer("input_mean", torch.zeros(in_dim))
        self.register_buffer("input_std", torch.ones(in_dim))

    @torch.no_grad()
    def fit_normaliser(self, x: torch.Tensor) -> None:
        """Input statistics from x [N, in]: mean and (population) std, a std below 1e-12
        set to 1 (MBPO's TensorStandardScaler)."""
        self.input_mean.copy_(x.mean(dim=0))
        std = x.std(dim=0, unbiased=False)
        self.input_std.copy_(torch.where(std < 1e-12, torch.ones_like(std), std))

    def _heads(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = out.split(self.out_dim, dim=-1)
        return mean, losses.soft_bounded_log_var(raw, self.min_log_var, self.max_log_var)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_var), each [E, N, D], for raw inputs x [N, in] (shared) or [E, N, in]
        (one set per member)."""
        h = (x - self.input_mean) / self.input_std
        if h.dim() == 2:
            h = h.expand(self.num_members, -1, -1)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = F.silu(torch.baddbmm(b, h, w))
        return self._heads(torch.baddbmm(self.biases[-1], h, self.weights[-1]))

    def member(self, x: torch.Tensor, e: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Member e alone: (mean, log_var) [N, D] for raw inputs x [N, in]."""
        h = (x - self.input_mean) / self.input_std
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = F.silu(torch.addmm(b[e], h, w[e]))
        return self._heads(torch.addmm(self.biases[-1][e], h, self.weights[-1][e]))


class EnsembleDynamics:
    """The dynamics ensemble with its optimiser, fitting procedure, elites and generator.

    Predicts y = [r, s' - s] [D = 1 + O] from x = [s, a]; `step` turns a prediction of
    chosen members into (r, s')."""

    def __init__(self, obs_dim: int, act_dim: int, m, seed: int,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.num_members, self.num_elites = m.ensemble_size, m.num_elites
        self.decays = tuple(m.model_weight_decay)
        self.bound_coef = m.log_var_bound_coef
        self.batch_size = m.model_batch_size
        self.holdout_ratio, self.max_holdout = m.holdout_ratio, m.max_holdout
        self.max_epochs_since_update = m.max_epochs_since_update
        self.max_epochs = m.model_max_epochs
        init = torch.Generator().manual_seed(seed)
        self.net = GaussianEnsemble(obs_dim + act_dim, 1 + obs_dim, self.num_members,
                                    tuple(m.model_hidden), init).to(self.device)
        self.flat = flatten_parameters_(self.net)
        self.params = list(self.net.parameters())
        self.opt = FlatAdam(self.flat, m.model_lr)
        # Before the first fit (never used: rollouts come after it) the first members.
        self.elites = torch.arange(self.num_elites)
        self.generator = torch.Generator().manual_seed(seed + 1)  # CPU: the draws are small
        self.fits = 0

    # ------------------------------------------------------------------ loss
    def loss(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The training loss for x [E, B, in], y [E, B, D] and each member's NLL [E]:
        sum over members of the Gaussian NLL + the weight decay + the bound term (bnn.py)."""
        mean, log_var = self.net(x)
        nll = losses.gaussian_nll(mean, log_var, y)
        net = self.net
        total = (nll.sum() + losses.weight_decay_penalty(list(net.weights), self.decays)
                 + losses.log_var_bound_penalty(net.min_log_var, net.max_log_var,
                                                self.bound_coef))
        return total, nll

    @torch.no_grad()
    def scores(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's (MSE [E], NLL [E]) on x [N, in] / y [N, D] or x [E, N, in] / y
        [E, N, D]."""
        mean, log_var = self.net(x)
        return losses.ensemble_mse(mean, y).cpu(), losses.gaussian_nll(mean, log_var, y).cpu()

    # ------------------------------------------------------------------ fitting
    def split(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """A random (held-out, training) split of n rows: min(int(n * ratio), max_holdout)
        held out (bnn.py)."""
        perm = torch.randperm(n, generator=self.generator)
        held = min(int(n * self.holdout_ratio), self.max_holdout)
        return perm[:held], perm[held:]

    def fit(self, inputs: torch.Tensor, targets: torch.Tensor) -> dict[str, float]:
        """Trains on inputs [N, in], targets [N, D] (on the model's device) until early
        stopping (or `model_max_epochs`), restores each member's best weights, picks the
        elites; returns the metrics (elite means)."""
        g, dev, E = self.generator, self.device, self.num_members
        held, train = self.split(inputs.shape[0])
        x_ho, y_ho = inputs[held.to(dev)], targets[held.to(dev)]
        x_tr, y_tr = inputs[train.to(dev)], targets[train.to(dev)]
        self.net.fit_normaliser(x_tr)
        n = x_tr.shape[0]
        rows = torch.randint(n, (E, n), generator=g)  # each member's bootstrap [E, n]
        layers = [*self.net.weights, *self.net.biases]
        best_layers = [p.detach().clone() for p in layers]
        best = torch.full((E,), math.inf)
        epochs = since_update = 0
        while self.max_epochs is None or epochs < self.max_epochs:
            r = rows.to(dev)
            for start in range(0, n, self.batch_size):
                b = r[:, start:start + self.batch_size]
                loss, _ = self.loss(x_tr[b], y_tr[b])
                self.opt.step(flat_grad(loss, self.params))
            epochs += 1
            rows = rows.gather(1, torch.argsort(torch.rand(E, n, generator=g), dim=1))
            mse, _ = self.scores(x_ho, y_ho)
            improved = mse < best * (1.0 - IMPROVEMENT)  # (best - mse) / best > 1 %
            if improved.any():
                mask = improved.to(dev)
                for p, keep in zip(layers, best_layers):
                    keep[mask] = p.detach()[mask]
                best = torch.where(improved, mse, best)
                since_update = 0
            else:
                since_update += 1
            if since_update > self.max_epochs_since_update:
                break
        with torch.no_grad():
            for p, keep in zip(layers, best_layers):
                p.copy_(keep)
        mse, nll = self.scores(x_ho, y_ho)
        self.elites = torch.argsort(mse, stable=True)[:self.num_elites]
        shown = rows[:, :self.max_holdout].to(dev)  # MBPO's training score: <= 5000 rows
        train_mse, train_nll = self.scores(x_tr[shown], y_tr[shown])
        self.fits += 1
        e = self.elites
        out = {mk.MBPO_HOLDOUT_MSE: mse[e].mean(), mk.MBPO_HOLDOUT_NLL: nll[e].mean(),
               mk.MBPO_TRAIN_MSE: train_mse[e].mean(), mk.MBPO_TRAIN_NLL: train_nll[e].mean(),
               mk.MBPO_MODEL_EPOCHS: epochs, mk.MBPO_TRANSITIONS: inputs.shape[0],
               mk.MBPO_MAX_LOG_VAR: self.net.max_log_var.detach().mean(),
               mk.MBPO_MIN_LOG_VAR: self.net.min_log_var.detach().mean()}
        out.update({f"{mk.MBPO_ELITE_PREFIX}{j}": int(i) for j, i in enumerate(e)})  # best first
        return {k: float(v) for k, v in out.items()}

    # ------------------------------------------------------------------ prediction
    @torch.no_grad()
    def step(self, obs: torch.Tensor, action: torch.Tensor, members: torch.Tensor,
             eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One model step: row i is predicted by member `members[i]` alone and sampled as
        mean + exp(log_var / 2) * eps[i]. obs [N, O], action [N, A], members [N] (long),
        eps [N, D] standard normal -> (reward [N], next_obs [N, O])."""
        x = torch.cat((obs, action), dim=-1)
        y = torch.empty(x.shape[0], 1 + self.obs_dim, device=x.device)
        for e in members.unique().tolist():
            rows = (members == e).nonzero().squeeze(1)
            mean, log_var = self.net.member(x[rows], e)
            y[rows] = mean + torch.exp(0.5 * log_var) * eps[rows]
        return y[:, 0], obs + y[:, 1:]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"params": self.flat.clone(), "opt": self.opt.state_dict(),
                "input_mean": self.net.input_mean.clone(),
                "input_std": self.net.input_std.clone(), "elites": self.elites.clone(),
                "generator": self.generator.get_state(), "fits": self.fits}

    def load_state_dict(self, state: dict) -> None:
        if state["params"].shape != self.flat.shape:
            raise ValueError(f"checkpoint's dynamics model has {state['params'].numel()} "
                             f"parameters, the config builds {self.flat.numel()}")
        self.flat.copy_(state["params"])
        self.opt.load_state_dict(state["opt"])
        self.net.input_mean.copy_(state["input_mean"])
        self.net.input_std.copy_(state["input_std"])
        self.elites = state["elites"].clone()
        self.generator.set_state(state["generator"])
        self.fits = int(state["fits"])


class MBPOAgent(SACAgent):
    """SAC (`SACAgent`, unchanged: acting, updates, evaluation) plus MBPO's dynamics
    ensemble, model buffer and rollouts. The loop calls `refresh` every
    `model_train_freq` steps and samples SAC's batches with `training_batch`."""

    def __init__(self, config, obs_dim: int, act_dim: int, seed: int,
                 device: torch.device | str = "cpu"):
        super().__init__(config, obs_dim, act_dim, seed, device)
        m = config.mbpo
        self.mbpo = m
        self.model = EnsembleDynamics(obs_dim, act_dim, m, seed + 4, self.device)
        self.schedule = tuple(m.rollout_schedule)
        self.rollout_batch = m.rollout_batch_size
        self.real_ratio = m.real_ratio
        self.rollout_length = rollout_length(0, self.schedule)
        # The largest buffer the schedule will ask for, checked now (not hours into a run).
        largest = model_buffer_capacity(max(self.schedule[2:]), m)
        check_fits(4 * largest * (2 * obs_dim + act_dim + 2),
                   f"the model buffer ({largest} transitions at the schedule's longest "
                   "rollouts; lower mbpo.rollout_batch_size or mbpo.model_retain_epochs)")
        self.model_buffer = ReplayBuffer(model_buffer_capacity(self.rollout_length, m),
                                         obs_dim, act_dim, seed + 6)

    # ------------------------------------------------------------------ model side
    def refresh(self, replay: ReplayBuffer, epoch: int) -> dict[str, float]:
        """Fits the model on the replay buffer, sets the rollout length of `epoch` (resizing
        the model buffer to it), and branches a batch of rollouts; returns the metrics."""
        t0 = time.perf_counter()
        n = replay.size
        obs, next_obs = replay.obs[:n], replay.next_obs[:n]
        inputs = torch.cat((obs, replay.action[:n]), dim=1).to(self.device)
        targets = torch.cat((replay.reward[:n, None], next_obs - obs), dim=1).to(self.device)
        metrics = self.model.fit(inputs, targets)
        t1 = time.perf_counter()
        self.rollout_length = rollout_length(epoch, self.schedule)
        capacity = model_buffer_capacity(self.rollout_length, self.mbpo)
        if capacity != self.model_buffer.capacity:
            self.model_buffer.resize(capacity)
        metrics.update(self.branch(replay, self.rollout_length))
        metrics[mk.PERF_MODEL_FIT_S] = t1 - t0
        metrics[mk.PERF_ROLLOUT_S] = time.perf_counter() - t1
        return metrics

    @torch.no_grad()
    def branch(self, replay: ReplayBuffer, length: int) -> dict[str, float]:
        """`rollout_batch_size` model rollouts of `length` steps from replay states, with the
        current policy's samples and a random elite per row and step, into the model
        buffer."""
        g, dev = self.model.generator, self.device
        n, elites = self.rollout_batch, self.model.elites
        obs = replay.obs[torch.randint(replay.size, (n,), generator=g)].to(dev)
        reward_sum = torch.zeros((), dtype=torch.float64, device=dev)
        for _ in range(length):
            noise = torch.randn(n, self.act_dim, generator=g).to(dev)
            action, _ = self.actor.sample(obs, noise)
            members = elites[torch.randint(len(elites), (n,), generator=g)].to(dev)
            eps = torch.randn(n, 1 + self.obs_dim, generator=g).to(dev)
            reward, next_obs = self.model.step(obs, action, members, eps)
            self.model_buffer.add_batch(obs, action, reward, torch.ones(n), next_obs)
            reward_sum += reward.sum(dtype=torch.float64)
            obs = next_obs
        return {mk.MBPO_ROLLOUT_LENGTH: float(length),
                mk.MBPO_MODEL_BUFFER_SIZE: float(self.model_buffer.size),
                mk.MBPO_MODEL_REWARD_MEAN: float(reward_sum) / (n * max(length, 1))}

    def training_batch(self, replay: ReplayBuffer, batch_size: int,
                       device: torch.device | str = "cpu") -> Batch:
        """int(batch_size * real_ratio) real transitions, then the rest from the model buffer
        (mbpo.py's _training_batch); all real when real_ratio = 1."""
        n_real = int(batch_size * self.real_ratio)  # mbpo.py's int()
        real = replay.sample(n_real, device)
        if n_real == batch_size:
            return real
        fake = self.model_buffer.sample(batch_size - n_real, device)
        return Batch(*(torch.cat((r, f)) for r, f in zip(real.tensors(), fake.tensors())))

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return super().state_dict() | {"model": self.model.state_dict(),
                                       "model_buffer": self.model_buffer.state_dict(),
                                       "rollout_length": self.rollout_length}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.model.load_state_dict(state["model"])
        capacity = state["model_buffer"]["capacity"]
        if capacity != self.model_buffer.capacity:
            self.model_buffer.resize(capacity)
        self.model_buffer.load_state_dict(state["model_buffer"])
        self.rollout_length = int(state["rollout_length"])

    def parameters_finite(self) -> bool:
        return super().parameters_finite() and bool(torch.isfinite(self.model.flat).all())


class MBPOTrainer(Trainer):
    """Trainer's loop, evaluation, checkpoints and logging with `MBPOAgent`: every
    `model_train_freq` policy steps after `start_steps` the model is refit and rolled out
    (before that step's updates), and SAC's batches mix real and model data."""

    def _build_learner(self, obs_dim: int, act_dim: int) -> None:
        c = self.config
        self.replay = ReplayBuffer(c.agent.replay_size, obs_dim, act_dim, self.seed + 2)
        self.action_buffer = None
        self.agent = MBPOAgent(c, obs_dim, act_dim, self.seed, self.device)

    def _learn(self) -> None:
        c = self.config
        t = self.state.step - c.start_steps - 1  # 0 at the first learning step
        if t >= 0 and t % c.mbpo.model_train_freq == 0 and c.mbpo.real_ratio < 1.0:
            self._log_model(self.agent.refresh(self.replay, t // c.mbpo.epoch_length))
        super()._learn()

    def _sample_batch(self) -> Batch:
        return self.agent.training_batch(self.replay, self.config.agent.batch_size,
                                         self.device)

    def _log_model(self, metrics: dict[str, float]) -> None:
        bad = [k for k, v in metrics.items() if not np.isfinite(v)]
        if bad or not self.agent.parameters_finite():
            raise NonFiniteError(
                f"non-finite {', '.join(bad) or 'weights'} in MBPO's dynamics model at step "
                f"{self.state.step}: lower --config.mbpo.model_lr; {self.checkpoint_note()}")
        self.logger.scalars(self.clock(), metrics)
