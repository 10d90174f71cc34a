"""The losses, as pure functions of tensors.

Equation numbers refer to the IRA paper (Gao et al., "Improving Policy Exploitation in
Online Reinforcement Learning with Instant Retrospect Action"; WORKSPACE.md's "Deviations,
and why" says where the code departs from it); TD3 and DDPG follow Fujimoto et al. (2018);
SAC's to Haarnoja et al., "Soft Actor-Critic Algorithms and Applications" (arXiv:1812.05905);
PPO's to Schulman et al., "Proximal Policy Optimization Algorithms" (arXiv:1707.06347); the
dynamics model's to MBPO (Janner et al. 2019, "When to Trust Your Model", arXiv:1906.08253),
which takes its probabilistic ensemble from PETS (Chua et al. 2018, arXiv:1805.12114). Shapes:
B batch, E critics (or ensemble members), A action dims, H feature width, K neighbours,
T rollout steps, D the model's output dims.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def smoothed_target_action(next_action: torch.Tensor, noise: torch.Tensor, noise_std: float,
                           noise_clip: float) -> torch.Tensor:
    """TD3's target policy smoothing: clip(pi'(s') + clip(eps, -c, c), -1, 1).

    next_action: [B, A] from the target actor; noise: [B, A] standard normal draws.
    noise_std = 0 gives DDPG's unsmoothed target action.
    """
    if noise_std == 0.0:
        return next_action
    eps = (noise * noise_std).clamp(-noise_clip, noise_clip)
    return (next_action + eps).clamp(-1.0, 1.0)


def td_target(reward: torch.Tensor, discount: torch.Tensor, next_q: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """y = r + gamma * discount * min_i Q'_i(s', a') (Eq. 10's y; Eq. 1 for DDPG).

    reward, discount: [B]; next_q: [E, B] target-critic values at (s', a'), reduced with a
    min over the E critics (clipped double Q; with E = 1 this is DDPG's target).
    discount is 0 at a termination and 1 otherwise (time limits are bootstrapped).
    """
    return reward + gamma * discount * next_q.min(dim=0).values


def critic_td_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """sum_i mean_b (Q_i(s, a) - y)^2, the TD part of Eq. 10 for every critic.

    q: [E, B]; target: [B] (no gradient flows into it).
    """
    return (q - target.detach()).pow(2).mean(dim=1).sum()


def actor_q_loss(q1: torch.Tensor, scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """-scale * mean_b Q_1(s, pi(s)): the deterministic policy gradient objective (Eq. 2).

    q1: [B]. `scale` (a constant) is 1 in the paper; `q_scale(q1)` for the TD3+BC form of
    the scale-free GAG (`ira.gag_scale = "q"`).
    """
    return -scale * q1.mean()


def q_scale(q1: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """1 / mean_b |Q_1(s, pi(s))|, detached (TD3+BC's lambda with alpha = 1, Fujimoto & Gu
    2021): with it the Q term's gradient no longer grows with the reward scale, so mu is
    relative to a policy gradient of a fixed size. q1: [B] -> a 0-d tensor."""
    return 1.0 / q1.detach().abs().mean().clamp_min(eps)


def gag_grad(action: torch.Tensor, anchor: torch.Tensor, reduction: str = "sum"
             ) -> torch.Tensor:
    """d/da of one state's GAG term ||a - a_opt||^2 (sum) or its mean over the A dims (mean),
    at a = pi(s): 2 (a - a_opt), divided by A for "mean". action, anchor: [B, A] -> [B, A]."""
    g = 2.0 * (action.detach() - anchor.detach())
    return g if reduction == "sum" else g / action.shape[-1]


def q_grad_scale(dq_da: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """The gradient-normalised form of the scale-free GAG (`ira.gag_scale = "grad"`):
    1 / mean_b ||dQ_1(s, a)/da|| at a = pi(s), detached, the Q term's weight. With it the
    policy gradient pulls each state's action with a force of ~1 whatever the reward scale,
    and GAG stays mu ||pi(s) - a_opt||^2, whose pull vanishes at a_opt; mu is then GAG's
    strength relative to a unit policy gradient: their per-state ratio is about
    mu * 2 ||pi(s) - a_opt||. (Scaling GAG instead, to match the policy gradient's mean norm,
    diverges as pi(s) reaches a_opt: results/gag-scale/README.md.)

    dq_da: [B, A] -> a 0-d tensor.
    """
    return 1.0 / dq_da.detach().norm(dim=-1).mean().clamp_min(eps)


def gag_diagnostics(dq_da: torch.Tensor, action: torch.Tensor, anchor: torch.Tensor,
                    weight: float | torch.Tensor, q_weight: float | torch.Tensor = 1.0,
                    reduction: str = "sum") -> dict[str, torch.Tensor]:
    """How GAG's pull compares with the policy gradient's, per state, as applied.

    dq_da: [B, A], dQ_1/da at pi(s); action (pi(s)), anchor (a_opt): [B, A]; `weight` the
    GAG term's weight (mu); `q_weight` the Q term's (1; `q_scale` for "q", `q_grad_scale`
    for "grad"). Returns 0-d tensors: `grad_ratio`, the median over states of
    ||weight * dGAG/da|| / ||q_weight * dQ/da||; `cosine`, the mean over states of the cosine
    between the Q-ascent direction dQ/da and GAG's descent direction (a_opt - pi(s)).
    """
    g_q = q_weight * dq_da.detach()
    g_gag = weight * gag_grad(action, anchor, reduction)
    ratio = g_gag.norm(dim=-1) / g_q.norm(dim=-1).clamp_min(1e-12)
    cosine = F.cosine_similarity(g_q, -g_gag, dim=-1, eps=1e-12)
    return {"grad_ratio": ratio.quantile(0.5), "cosine": cosine.mean()}


def unit_activity(phi: torch.Tensor) -> dict[str, torch.Tensor]:
    """How much of a ReLU layer is on: phi [N, H], the layer's output at N states.

    Returns 0-d tensors: `active_units`, the median over states of the share of the H units
    that are > 0; `silent_states`, the share of states at which none is (a critic whose last
    hidden layer is silent at s is constant in a there: dQ/da = 0, no policy gradient)."""
    share = (phi > 0).sum(dim=-1).float() / phi.shape[-1]               # [N]
    return {"active_units": share.quantile(0.5), "silent_states": (share == 0).float().mean()}


def rde_loss(phi_policy: torch.Tensor, phi_sub_target: torch.Tensor,
             alpha: float) -> torch.Tensor:
    """Representation discrepancy evolution, Eq. 9:
    alpha * sum_i mean_b < phi(s, pi(s); theta_i), phi(s, a_sub; theta'_i) >.

    phi_policy: [E, B, H] online-critic features (carries the gradient);
    phi_sub_target: [E, B, H] target-critic features at the runner-up neighbour
    (treated as a constant). Minimising it pushes the two representations apart.
    """
    inner = (phi_policy * phi_sub_target.detach()).sum(dim=-1)  # [E, B]
    return alpha * inner.mean(dim=1).sum()


def infonce_loss(phi_policy: torch.Tensor, phi_neighbours: torch.Tensor,
                 positive: torch.Tensor, alpha: float, temperature: float) -> torch.Tensor:
    """IRA(CL): alpha * InfoNCE with the best neighbour as the positive, the others negative.

    phi_policy: [E, B, H] online features at (s, pi(s)); phi_neighbours: [E, B, K, H]
    target features at the K neighbours (constants); positive: [B] int64, the index of
    a_opt among the K. Similarities are cosine similarities divided by `temperature`;
    the loss is sum_i mean_b of the cross-entropy of picking the positive.
    """
    anchor = F.normalize(phi_policy, dim=-1).unsqueeze(2)  # [E, B, 1, H]
    keys = F.normalize(phi_neighbours.detach(), dim=-1)  # [E, B, K, H]
    logits = (anchor * keys).sum(dim=-1) / temperature  # [E, B, K]
    e, b, k = logits.shape
    ce = F.cross_entropy(logits.reshape(e * b, k), positive.repeat(e), reduction="none")
    return alpha * ce.view(e, b).mean(dim=1).sum()


def peer_loss(phi_current: torch.Tensor, phi_next_target: torch.Tensor,
              beta: float) -> torch.Tensor:
    """PEER (He et al., 2023): beta * sum_i mean_b < phi(s, a; theta_i), phi(s', a'; theta'_i) >.

    phi_current: [E, B, H] online features at the replayed (s, a); phi_next_target:
    [E, B, H] target features at (s', a') with a' the (smoothed) target action.
    """
    inner = (phi_current * phi_next_target.detach()).sum(dim=-1)
    return beta * inner.mean(dim=1).sum()


def gag_penalty(action: torch.Tensor, anchor: torch.Tensor, mu: float | torch.Tensor,
                reduction: str = "sum") -> torch.Tensor:
    """Greedy action guidance, the constraint term of Eq. 12: mu * E_s ||pi(s) - a_opt||^2.

    action: [B, A] (carries the gradient); anchor: [B, A], a constant (a_opt for IRA, the
    single nearest neighbour for NNTD3, Eq. 13). reduction "sum" sums the squared error
    over action dimensions (the paper's squared norm); "mean" also averages over them (as
    the authors' code does, which scales the penalty down by 1/A).
    """
    sq = (action - anchor.detach()).pow(2)
    per_sample = sq.sum(dim=-1) if reduction == "sum" else sq.mean(dim=-1)
    return mu * per_sample.mean()


def rank_neighbours(target_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of a_opt and a_sub among K neighbours (Eq. 7): the best and the second best
    by min_i Q'_i(s, a).

    target_q: [B, K] (already reduced over critics). Ties go to the lower index, i.e. the
    nearer neighbour. Returns (opt [B], sub [B]) int64.
    """
    order = torch.sort(target_q, dim=1, descending=True, stable=True).indices
    return order[:, 0], order[:, 1]


def mu_schedule(step: int, start: float, end: float, horizon: int, shape: str,
                stages: int = 10, interval: int = 10_000, rate: float = 0.01) -> float:
    """The GAG weight mu after `step` updates.

    - "step" (default): piecewise constant, `stages` equal stages over `horizon` updates,
      levels evenly spaced from `start` to `end` (the paper's "stepwise decay ... to 0.1");
    - "linear": linear from start to end over `horizon`, then constant;
    - "constant": always `start`;
    - "geometric": the authors' code: every `interval` updates mu -= rate * (mu - end)
      (it never reaches `end`: after 1M updates with the defaults mu is still ~0.43).
    """
    if shape == "constant":
        return start
    if shape == "linear":
        frac = min(step / max(horizon, 1), 1.0)
        return start + frac * (end - start)
    if shape == "step":
        if stages <= 1:
            return start
        stage = min(int(step * stages / max(horizon, 1)), stages - 1)
        return start + stage * (end - start) / (stages - 1)
    if shape == "geometric":
        n = step // interval
        return end + (start - end) * math.pow(1.0 - rate, n)
    raise ValueError(f"unknown mu schedule {shape!r}")


# ---------------------------------------------------------------- SAC
LOG_2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
                      ) -> torch.Tensor:
    """log N(x; mean, diag(exp(log_std))^2), summed over the last dimension: [B, A] -> [B]
    (log_std may also be [A], shared by every row)."""
    z = (x - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - HALF_LOG_2PI).sum(dim=-1)


def tanh_gaussian_log_prob(pre_tanh: torch.Tensor, mean: torch.Tensor,
                           log_std: torch.Tensor) -> torch.Tensor:
    """log pi(a|s) of a = tanh(u), u ~ N(mean, std^2) (SAC's Appendix C, Eq. 21):
    log mu(u|s) - sum_i log(1 - tanh(u_i)^2).

    pre_tanh u, mean, log_std: [B, A] -> [B]. log(1 - tanh(u)^2) is computed as
    2 (log 2 - u - softplus(-2u)), the same value without the cancellation (and the log 0)
    of 1 - tanh(u)^2 once |u| is large.
    """
    correction = 2.0 * (LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return gaussian_log_prob(pre_tanh, mean, log_std) - correction.sum(dim=-1)


def sac_td_target(reward: torch.Tensor, discount: torch.Tensor, next_q: torch.Tensor,
                  next_log_prob: torch.Tensor, alpha: float | torch.Tensor,
                  gamma: float) -> torch.Tensor:
    """y = r + gamma * discount * (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s').

    The target of the soft Q loss (Eq. 5) with the soft value of Eq. 3 estimated from one
    sampled a' and the min over the twin target critics (the paper's two Q-functions).
    reward, discount, next_log_prob: [B]; next_q: [E, B]. discount is 0 only at a
    termination (time limits are bootstrapped).
    """
    soft_value = next_q.min(dim=0).values - alpha * next_log_prob
    return reward + gamma * discount * soft_value


def sac_actor_loss(q_pi: torch.Tensor, log_prob: torch.Tensor,
                   alpha: float | torch.Tensor) -> torch.Tensor:
    """mean_b (alpha log pi(a|s) - min_i Q_i(s, a)) with a = tanh(mean + std * eps) drawn with
    the reparameterisation (Eq. 7 in the form of Eq. 9). q_pi: [E, B]; log_prob: [B]."""
    return (alpha * log_prob - q_pi.min(dim=0).values).mean()


def sac_temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor,
                         target_entropy: float) -> torch.Tensor:
    """-mean_b log(alpha) * (log pi(a|s) + H_target): Eq. 18's J(alpha) = E[-alpha log pi -
    alpha H_target] with the temperature parameterised by its log, as softlearning (the
    authors' code) and SB3 do (same sign of the gradient, alpha stays positive).

    log_alpha: 0-d (carries the gradient); log_prob: [B] (a constant here).
    """
    return -(log_alpha * (log_prob.detach() + target_entropy)).mean()


# ---------------------------------------------------------------- PPO
def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over the last dimension: [..., A] -> [...]."""
    return (log_std + 0.5 + HALF_LOG_2PI).sum(dim=-1)


def ppo_clip_loss(log_prob: torch.Tensor, old_log_prob: torch.Tensor,
                  advantages: torch.Tensor, clip: float) -> tuple[torch.Tensor, torch.Tensor]:
    """-L^CLIP (Eq. 7): -mean_b min(r A, clip(r, 1 - eps, 1 + eps) A), r = pi / pi_old.

    log_prob (carries the gradient), old_log_prob, advantages: [B]. Returns (loss, the
    log-ratio [B], for the clip fraction and KL metrics).
    """
    log_ratio = log_prob - old_log_prob.detach()
    ratio = torch.exp(log_ratio)
    surrogate = torch.minimum(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip)
                              * advantages)
    return -surrogate.mean(), log_ratio


def ppo_value_loss(value: torch.Tensor, old_value: torch.Tensor, returns: torch.Tensor,
                   clip: float | None) -> torch.Tensor:
    """L^VF of Eq. 9, 0.5 mean_b (V(s) - R)^2; with `clip` openai/baselines' clipped form
    0.5 mean_b max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2). All [B]."""
    err = (value - returns).pow(2)
    if clip is not None:
        clipped = old_value + (value - old_value).clamp(-clip, clip)
        err = torch.maximum(err, (clipped - returns).pow(2))
    return 0.5 * err.mean()


def gae(reward: torch.Tensor, discount: torch.Tensor, last: torch.Tensor,
        value: torch.Tensor, next_value: torch.Tensor, gamma: float,
        lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates over one rollout (Eq. 11-12), and the value targets.

    delta_t = r_t + gamma * discount_t * V(s_{t+1}) - V(s_t)          (Eq. 12)
    A_t = delta_t + gamma * lambda * (1 - last_t) * A_{t+1},  A_T = 0   (Eq. 11)
    reward, discount, last, value (V(s_t)), next_value (V(s_{t+1}), the true next state:
    the final observation at an episode's end): [T]. discount_t is 0 at a termination
    (nothing to bootstrap) and 1 at a time limit, where V(s_{t+1}) is bootstrapped; last_t
    (the episode ended after step t, either way) stops the sum at the episode's end. The
    rollout's own end needs no flag: its last delta already bootstraps. Returns
    (advantages [T], returns = advantages + value [T]), float32; computed backwards in
    float64.
    """
    r, d, e = reward.tolist(), discount.tolist(), last.tolist()
    v, nv = value.tolist(), next_value.tolist()
    out = [0.0] * len(r)
    running = 0.0
    for t in range(len(r) - 1, -1, -1):
        delta = r[t] + gamma * d[t] * nv[t] - v[t]
        running = delta + gamma * lam * (0.0 if e[t] else running)
        out[t] = running
    adv = torch.tensor(out, dtype=torch.float32, device=value.device)
    return adv, adv + value


# ---------------------------------------------------------------- MBPO's dynamics model
def soft_bounded_log_var(raw: torch.Tensor, min_log_var: torch.Tensor,
                         max_log_var: torch.Tensor) -> torch.Tensor:
    """PETS' soft bounds on a predicted log-variance (as its code and MBPO's bnn.py do it):
    v = max - softplus(max - raw), then min + softplus(v - min).

    raw: [..., D]; min_log_var, max_log_var: [D] (learnt, so the gradient reaches them).
    The result lies in (min, max + softplus(min - max)]: the second softplus can lift a value
    just below max by at most log(1 + exp(min - max)) (2.8e-5 at the initial -10 and 0.5).
    """
    v = max_log_var - F.softplus(max_log_var - raw)
    return min_log_var + F.softplus(v - min_log_var)


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor
                 ) -> torch.Tensor:
    """Each member's Gaussian negative log-likelihood of `target`, as MBPO's (and PETS')
    training loss: mean over rows and dims of (mean - y)^2 exp(-log_var) + log_var, which is
    2 x the NLL per dimension minus log(2 pi) (PETS Sec. 4.1, loss_Gauss, per row and dim).

    mean, log_var: [E, B, D]; target: [E, B, D] or [B, D] (shared). Returns [E].
    """
    return ((mean - target).pow(2) * torch.exp(-log_var) + log_var).mean(dim=(1, 2))


def ensemble_mse(mean: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each member's mean squared error, mean over rows and dims (MBPO's held-out score for
    early stopping and elites): mean [E, B, D], target [E, B, D] or [B, D] -> [E]."""
    return (mean - target).pow(2).mean(dim=(1, 2))


def log_var_bound_penalty(min_log_var: torch.Tensor, max_log_var: torch.Tensor,
                          coef: float) -> torch.Tensor:
    """coef * (sum max_log_var - sum min_log_var): pulls the learnt bounds together so that
    they stay tight (PETS, MBPO's bnn.py with coef 0.01). [D], [D] -> 0-d."""
    return coef * (max_log_var.sum() - min_log_var.sum())


def weight_decay_penalty(weights: list[torch.Tensor], decays: tuple[float, ...]
                         ) -> torch.Tensor:
    """sum_l decay_l * ||W_l||^2 / 2 over the layers' weights (not biases): MBPO's L2 terms
    (TensorFlow's l2_loss), added to the loss, one rate per layer. -> 0-d."""
    return sum(d * w.pow(2).sum() / 2 for w, d in zip(weights, decays))
