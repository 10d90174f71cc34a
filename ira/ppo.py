"""PPO (Schulman et al. 2017, arXiv:1707.06347) for continuous control, on-policy.

It follows CleanRL's `ppo_continuous_action.py`, i.e. openai/baselines' ppo2 with the
MuJoCo details of "The 37 Implementation Details of PPO" (Huang et al. 2022): one
environment, rollouts of 2048 policy steps, 10 epochs of 32 minibatches, GAE(0.99, 0.95),
the clipped objective (Eq. 7) with a clipped value loss, separate 64-64 tanh MLPs with
orthogonal initialisation, a state-independent log-std, Adam (eps 1e-5) with the learning
rate annealed linearly to 0, global gradient-norm clipping at 0.5, per-minibatch advantage
normalisation, observation normalisation (running mean/std, clipped to +-10) and reward
scaling by the running std of the discounted return (clipped to +-10). Deviations from it
(all listed in WORKSPACE.md): time limits are bootstrapped (CleanRL treats them as
terminal), the return accumulator of the reward scaling restarts at every episode end (as
SB3's VecNormalize; gymnasium's only at terminations), evaluation is deterministic (the
mean action) on a separate environment with the normaliser frozen.

Pieces:
- `RunningMeanStd`: running mean/variance (Chan et al.'s parallel update), float64;
- `Rollout`: the preallocated rollout storage;
- `PPOAgent`: networks, normalisers, rollout, `update()` over a full rollout;
- `PPOTrainer`: `loop.Trainer` with PPO's learner, acting and learning step, and no replay
  buffer; evaluation, checkpoints, logging and the run loop are Trainer's own.

Checkpoints fall wherever Trainer takes them (inside rollouts, and inside episodes); the
partial rollout is part of the checkpoint (it is small: at most 2048 rows), with the
normalisers' statistics, the return accumulator and the current normalised observation, so
a resumed run continues bit-identically without aligning checkpoints to rollouts.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ira import faults, losses
from ira import metric_keys as mk
from ira.algorithms import LearnerDefaults
from ira.loop import Trainer
from ira.networks import TanhMLP, flat_grad, flatten_parameters_
from ira.optim import FlatAdam

NORM_EPS = 1e-8  # added to the variances before dividing (baselines' VecNormalize)


class RunningMeanStd:
    """Running mean and variance of samples of `shape`, merged batch by batch (Chan et al.
    1979), starting from mean 0, variance 1 and a pseudo-count of `epsilon`, as openai/
    baselines' RunningMeanStd. float64 numpy arrays."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        """Adds the samples x [N, *shape]."""
        x = np.asarray(x, np.float64)
        n = x.shape[0]
        if n == 1:  # one step's sample (every step): the same numbers without the reductions
            batch_mean, batch_var = x[0], 0.0
        else:
            batch_mean, batch_var = x.mean(axis=0), x.var(axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total
        self.mean = np.asarray(self.mean + delta * n / total)
        self.var = np.asarray(m2 / total)
        self.count = total

    def state_dict(self) -> dict:
        return {"mean": torch.from_numpy(np.array(self.mean, np.float64)),
                "var": torch.from_numpy(np.array(self.var, np.float64)), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean = state["mean"].numpy().astype(np.float64)
        self.var = state["var"].numpy().astype(np.float64)
        self.count = float(state["count"])


class Rollout:
    """The transitions of one rollout, T = `capacity` rows, preallocated.

    obs [T, O] and next_obs [T, O] (normalised, as the policy saw them; next_obs is the
    true next observation, also at an episode's end), action [T, A] (the sampled,
    unclipped action), reward [T] (scaled), discount [T] (0 at a termination), last [T]
    (1 where the episode ended after the step).
    """

    FIELDS = ("obs", "next_obs", "action", "reward", "discount", "last")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.obs = torch.zeros(capacity, obs_dim)
        self.next_obs = torch.zeros(capacity, obs_dim)
        self.action = torch.zeros(capacity, act_dim)
        self.reward = torch.zeros(capacity)
        self.discount = torch.zeros(capacity)
        self.last = torch.zeros(capacity)
        self.size = 0
        # numpy views for `add`, one row per environment step (a torch row write is ~5-25 us)
        self._views = tuple(getattr(self, k).numpy() for k in self.FIELDS)

    @property
    def full(self) -> bool:
        return self.size == self.capacity

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: float,
            discount: float, last: bool) -> None:
        i = self.size
        for view, value in zip(self._views, (obs, next_obs, action, reward, discount,
                                             float(last))):
            view[i] = value
        self.size = i + 1

    def state_dict(self) -> dict:
        n = self.size
        return {"size": n, **{k: getattr(self, k)[:n].clone() for k in self.FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        if n > self.capacity:
            raise ValueError(f"checkpointed rollout of {n} steps > ppo.rollout_steps "
                             f"{self.capacity}")
        for k in self.FIELDS:
            getattr(self, k)[:n] = state[k]
        self.size = n


class ActorCritic(nn.Module):
    """The policy mean, its state-independent log-std and the value, as one module so that
    all their parameters are one flat vector (one Adam, one gradient-norm clip)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], init_log_std: float,
                 generator: torch.Generator):
        super().__init__()
        self.mean = TanhMLP(obs_dim, act_dim, hidden, out_gain=0.01, generator=generator)
        self.value = TanhMLP(obs_dim, 1, hidden, out_gain=1.0, generator=generator)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))


class PPOAgent(LearnerDefaults):
    action_buffer = None

    def __init__(self, config, obs_dim: int, act_dim: int, seed: int,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        p = config.ppo
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.gamma = config.agent.discount
        self.lam = p.gae_lambda
        self.clip = p.clip
        self.clip_value = p.clip_value
        self.value_coef, self.entropy_coef = p.value_coef, p.entropy_coef
        self.max_grad_norm = p.max_grad_norm
        self.epochs, self.minibatches = p.epochs, p.minibatches
        self.normalize_advantages = p.normalize_advantages
        self.target_kl = p.target_kl
        self.lr, self.anneal_lr, self.anneal_steps = p.lr, p.anneal_lr, p.anneal_steps
        self.normalize_obs, self.obs_clip = p.normalize_obs, p.obs_clip
        self.scale_rewards, self.reward_clip = p.scale_rewards, p.reward_clip

        init = torch.Generator().manual_seed(seed)
        self.net = ActorCritic(obs_dim, act_dim, tuple(p.hidden), p.init_log_std,
                               init).to(self.device)
        self.flat = flatten_parameters_(self.net)
        self.params = list(self.net.parameters())
        self.opt = FlatAdam(self.flat, p.lr, eps=p.adam_eps)
        self.generator = torch.Generator().manual_seed(seed + 1)  # minibatch order
        self.rollout = Rollout(p.rollout_steps, obs_dim, act_dim)
        self.obs_rms = RunningMeanStd((obs_dim,))
        self.return_rms = RunningMeanStd(())
        self.discounted_return = 0.0  # of the episode so far, for the reward scaling
        self._obs_n: np.ndarray | None = None  # the current observation, normalised
        self.num_updates = 0  # gradient steps (minibatches)
        self.iterations = 0  # rollouts learnt from

    # ------------------------------------------------------------------ normalisers
    def normalize(self, obs: np.ndarray, update: bool) -> np.ndarray:
        """obs [O] or [N, O] (raw) -> clip((obs - mean) / sqrt(var + eps), +-obs_clip)
        float32, after adding it to the statistics if `update` (one observation)."""
        if not self.normalize_obs:
            return np.asarray(obs, np.float32)
        if update:
            self.obs_rms.update(np.asarray(obs, np.float64)[None])
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + NORM_EPS)
        return np.clip(z, -self.obs_clip, self.obs_clip).astype(np.float32)

    def return_scale(self) -> float:
        """The running std of the discounted return (1 without reward scaling)."""
        return math.sqrt(self.return_rms.var + NORM_EPS) if self.scale_rewards else 1.0

    def scale_reward(self, reward: float, last: bool) -> float:
        """reward / std of the discounted return, clipped (baselines' VecNormalize; the
        return restarts after each episode end, as in SB3's)."""
        if not self.scale_rewards:
            return reward
        self.discounted_return = self.discounted_return * self.gamma + reward
        self.return_rms.update(np.array([self.discounted_return]))
        scaled = float(np.clip(reward / self.return_scale(), -self.reward_clip,
                               self.reward_clip))
        if last:
            self.discounted_return = 0.0
        return scaled

    # ------------------------------------------------------------------ acting
    def _mean(self, obs_n: np.ndarray) -> np.ndarray:
        """The policy mean [A] for one normalised observation [O] (numpy on the CPU)."""
        if self.device.type == "cpu":
            return self.net.mean.forward_one(obs_n)
        with torch.no_grad():
            o = torch.from_numpy(obs_n).to(self.device).unsqueeze(0)
            return self.net.mean(o)[0].cpu().numpy()

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Evaluation: the mean action for obs [obs_dim], clipped to [-1, 1], with the
        normaliser's statistics as they are (not updated)."""
        mean = self._mean(self.normalize(obs, update=False))
        return np.clip(mean, -1.0, 1.0).astype(np.float32)

    def explore(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Training: a ~ N(mean(s), std^2) for obs [obs_dim], eps drawn from `rng`. The first
        observation of an episode enters the normaliser here, the others in `store`."""
        if self._obs_n is None:
            self._obs_n = self.normalize(obs, update=True)
        mean = self._mean(self._obs_n)
        std = np.exp(self.net.log_std.detach().cpu().numpy())
        return (mean + std * rng.standard_normal(self.act_dim)).astype(np.float32)

    def store(self, action: np.ndarray, step) -> None:
        """Stores the step taken with `action` from the current observation."""
        next_n = self.normalize(step.obs, update=True)
        reward = self.scale_reward(step.reward, step.last)
        self.rollout.add(self._obs_n, next_n, action, reward, step.discount, step.last)
        self._obs_n = None if step.last else next_n

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """V(s) in reward units (the value times the return scale) for obs [N, O] (raw): [1, N].
        The action is ignored: PPO learns no Q; the evaluation compares V with the MC return."""
        n = torch.from_numpy(self.normalize(obs.cpu().numpy(), update=False))
        return self.net.value(n.to(self.device)).T * self.return_scale()

    # ------------------------------------------------------------------ learning
    def update(self, want_metrics: bool = True) -> dict[str, torch.Tensor]:
        """`epochs` passes of `minibatches` gradient steps over the full rollout; empties it.

        Returns the metrics of the last minibatch (losses, entropy, approximate KL), the
        clip fraction over all minibatches, and the value's explained variance on the rollout
        before the update (float tensors, 0-d)."""
        ro = self.rollout
        t = ro.size
        if self.anneal_lr:  # CleanRL: lr * (1 - steps before this rollout / budget)
            done = self.iterations * ro.capacity
            self.opt.lr = self.lr * max(1.0 - done / self.anneal_steps, 0.0)
        obs, actions = ro.obs[:t].to(self.device), ro.action[:t].to(self.device)
        with torch.no_grad():
            both = self.net.value(torch.cat((obs, ro.next_obs[:t].to(self.device)))).squeeze(-1)
            value, next_value = both[:t], both[t:]
            old_log_prob = losses.gaussian_log_prob(actions, self.net.mean(obs),
                                                    self.net.log_std)
        advantages, returns = losses.gae(ro.reward[:t], ro.discount[:t], ro.last[:t], value,
                                         next_value, self.gamma, self.lam)
        size = t // self.minibatches
        clipped = torch.zeros((), device=self.device)
        steps = 0
        value_clip = self.clip if self.clip_value else None
        for _ in range(self.epochs):
            order = torch.randperm(t, generator=self.generator).to(self.device)
            for start in range(0, t, size):
                idx = order[start:start + size]
                log_prob = losses.gaussian_log_prob(actions[idx], self.net.mean(obs[idx]),
                                                    self.net.log_std)
                adv = advantages[idx]
                if self.normalize_advantages:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                policy_loss, log_ratio = losses.ppo_clip_loss(log_prob, old_log_prob[idx],
                                                              adv, self.clip)
                value_loss = losses.ppo_value_loss(self.net.value(obs[idx]).squeeze(-1),
                                                   value[idx], returns[idx], value_clip)
                entropy = losses.gaussian_entropy(self.net.log_std)  # the same for every s
                loss = (policy_loss - self.entropy_coef * entropy
                        + self.value_coef * value_loss)  # Eq. 9, as a loss
                grad = flat_grad(loss, self.params)
                # torch.nn.utils.clip_grad_norm_'s rule on the one flat gradient
                grad.mul_((self.max_grad_norm / (grad.norm() + 1e-6)).clamp(max=1.0))
                self.opt.step(grad)
                self.num_updates += 1
                steps += 1
                with torch.no_grad():
                    ratio = log_ratio.exp()
                    clipped += ((ratio - 1.0).abs() > self.clip).float().mean()
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()  # the k3 estimator
                faults.kill_if("update")
                faults.signal_if("update")
            if self.target_kl is not None and float(approx_kl) > self.target_kl:
                break
        self.iterations += 1
        ro.size = 0
        if not want_metrics:
            return None
        f64 = torch.float64
        m = {mk.TRAIN_POLICY_LOSS: policy_loss.detach(), mk.TRAIN_VALUE_LOSS: value_loss.detach(),
             mk.TRAIN_ENTROPY: entropy.detach(), mk.TRAIN_APPROX_KL: approx_kl,
             mk.TRAIN_CLIP_FRACTION: clipped / steps,
             mk.TRAIN_LR: torch.tensor(self.opt.lr, dtype=f64),
             mk.TRAIN_STD: self.net.log_std.detach().exp().mean(),
             mk.TRAIN_EPOCHS: torch.tensor(steps / self.minibatches, dtype=f64),
             mk.TRAIN_VALUE_MEAN: value.mean() * self.return_scale(),  # reward units
             mk.TRAIN_RETURN_SCALE: torch.tensor(self.return_scale(), dtype=f64)}
        var_returns = returns.var(unbiased=False)
        if float(var_returns) > 0:  # undefined for constant returns: left out, not faked
            m[mk.TRAIN_EXPLAINED_VARIANCE] = 1.0 - (returns - value).var(unbiased=False) \
                / var_returns
        return m

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything a resume needs, at any step: with the current observation as the policy
        saw it (normalised with the statistics of its arrival; None at an episode's end)."""
        obs_n = None if self._obs_n is None else torch.from_numpy(self._obs_n.copy())
        return {"params": self.flat.clone(), "opt": self.opt.state_dict(), "obs_n": obs_n,
                "lr": self.opt.lr, "generator": self.generator.get_state(),
                "num_updates": self.num_updates, "iterations": self.iterations,
                "obs_rms": self.obs_rms.state_dict(), "return_rms": self.return_rms.state_dict(),
                "discounted_return": self.discounted_return,
                "rollout": self.rollout.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if state["params"].shape != self.flat.shape:
            raise ValueError(f"checkpoint has {state['params'].numel()} parameters, the config "
                             f"builds {self.flat.numel()}")
        self.flat.copy_(state["params"])
        self.opt.load_state_dict(state["opt"])
        self.opt.lr = float(state["lr"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        self.iterations = int(state["iterations"])
        self.obs_rms.load_state_dict(state["obs_rms"])
        self.return_rms.load_state_dict(state["return_rms"])
        self.discounted_return = float(state["discounted_return"])
        self.rollout.load_state_dict(state["rollout"])
        self._obs_n = None if state["obs_n"] is None else state["obs_n"].numpy().copy()

    def parameters_finite(self) -> bool:
        """Whether all weights are finite (a host sync: once per rollout)."""
        return bool(torch.isfinite(self.flat).all())


class PPOTrainer(Trainer):
    """Trainer's loop, evaluation, checkpoints and logging with PPO as the learner: it acts
    with its stochastic policy from the first step, keeps each step in its rollout, and
    learns once the rollout is full. No replay buffer (and so no retrieval probes)."""

    def _build_learner(self, obs_dim: int, act_dim: int) -> None:
        self.replay = self.action_buffer = None
        self.agent = PPOAgent(self.config, obs_dim, act_dim, self.seed, self.device)

    def _choose_action(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.explore(obs, self.rng)

    def _store(self, obs: np.ndarray, action: np.ndarray, step) -> None:
        self.agent.store(action, step)

    def _learn(self) -> None:
        if self.agent.rollout.full:
            self._log_train(self.agent.update(want_metrics=True))
