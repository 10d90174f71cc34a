"""Actor and an ensemble of critics evaluated as one batched network.

The E critics (E = 2 for TD3's twin critics, 1 for DDPG) share one set of stacked weights
`[E, in, out]`, so a forward pass over all of them is three `baddbmm` calls instead of
3 E small matmuls. Every network keeps its parameters as views into one flat vector
(`flatten_parameters_`), so that the optimizer step and the Polyak update are one vector
operation each instead of one per tensor. Initialisation matches `torch.nn.Linear`
(uniform in +-1/sqrt(fan_in) for weights and biases), as in Fujimoto et al.'s TD3.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ira.losses import tanh_gaussian_log_prob


def flatten_parameters_(module: nn.Module) -> torch.Tensor:
    """Re-binds every parameter of `module` as a view into one new flat vector.

    Returns the flat vector [P] (not itself a parameter). In-place updates of it change
    the module's parameters; autograd still sees the original leaf parameters.
    """
    params = list(module.named_parameters())
    flat = torch.cat([p.detach().reshape(-1) for _, p in params])
    offset = 0
    for name, p in params:
        n = p.numel()
        owner = module
        *path, leaf = name.split(".")
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, leaf, nn.Parameter(flat[offset:offset + n].view_as(p),
                                          requires_grad=p.requires_grad))
        offset += n
    return flat


def flat_grad(loss: torch.Tensor, params: list[nn.Parameter]) -> torch.Tensor:
    """d loss / d params, concatenated in parameter order: [P]."""
    grads = torch.autograd.grad(loss, params)
    return torch.cat([g.reshape(-1) for g in grads])


def _uniform_(t: torch.Tensor, fan_in: int, generator: torch.Generator | None) -> None:
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=generator)


def mlp_one(module: nn.Module, x: np.ndarray, activation=None) -> np.ndarray:
    """The last layer's output [out] of `module.layers` (nn.Linear; `activation` between
    them, ReLU if None) for one input [in], in numpy on the live CPU parameters, float32: what
    the torch forward computes, equal to fp32 rounding (numpy's gemv adds in another order),
    not bitwise.

    Acting takes one of these per environment step: ~20 us hot where a torch forward of one
    row (~8 dispatches) takes ~120-150 us (`bench/README.md`, "Around the update").
    """
    # Views of the parameters, rebuilt when they were re-bound (flatten_parameters_ and .to()
    # move every parameter, the first layer's weight included).
    key = module.layers[0].weight.data_ptr()
    if key != module.__dict__.get("_np_key"):
        module._np_layers = [(layer.weight.detach().numpy(), layer.bias.detach().numpy())
                             for layer in module.layers]
        module._np_key = key
    x = np.asarray(x, dtype=np.float32)
    *hidden, (w, b) = module._np_layers
    for wh, bh in hidden:
        x = wh @ x + bh
        x = np.maximum(x, 0.0) if activation is None else activation(x)
    return w @ x + b


class Actor(nn.Module):
    """Deterministic policy: obs [B, obs_dim] -> tanh-squashed action [B, act_dim]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        sizes = (obs_dim, *hidden, act_dim)
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        for layer in self.layers:
            _uniform_(layer.weight, layer.in_features, generator)
            _uniform_(layer.bias, layer.in_features, generator)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return torch.tanh(self.layers[-1](x))

    def act_one(self, obs: np.ndarray) -> np.ndarray:
        """pi(obs) for one observation [obs_dim] -> [act_dim] float32 (`mlp_one`)."""
        return np.tanh(mlp_one(self, obs))


class EnsembleCritic(nn.Module):
    """E state-action value networks with stacked weights.

    Each member is an MLP on concat(obs, action) with ReLU hidden layers; its penultimate
    activation (the output of the last hidden ReLU) is the representation phi(s, a) of the
    paper's Eq. 3 (Q = <phi(s, a; theta_+), theta_->).
    """

    def __init__(self, obs_dim: int, act_dim: int, num_members: int = 2,
                 hidden: tuple[int, ...] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        self.num_members = num_members
        sizes = (obs_dim + act_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(num_members, fan_in, fan_out)
            b = torch.empty(num_members, 1, fan_out)
            for e in range(num_members):  # same draw order as E separate nn.Linear layers
                _uniform_(w[e], fan_in, generator)
                _uniform_(b[e], fan_in, generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def _inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """concat(obs, action) as [E, N, obs_dim + act_dim]; inputs may be [N, .] or [E, N, .]."""
        if obs.dim() != action.dim():  # one input shared by all members, one per member
            if obs.dim() == 2:
                obs = obs.expand(action.shape[0], -1, -1)
            else:
                action = action.expand(obs.shape[0], -1, -1)
        x = torch.cat((obs, action), dim=-1)
        return x.expand(self.num_members, -1, -1) if x.dim() == 2 else x

    def features(self, obs: torch.Tensor, action: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (q [E, N], phi [E, N, hidden[-1]]) for obs [N, O] and action [N, A]
        (either may also be [E, N, .] to give each member its own inputs)."""
        h = self._inputs(obs, action)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = F.relu(torch.baddbmm(b, h, w))
        q = torch.baddbmm(self.biases[-1], h, self.weights[-1]).squeeze(-1)
        return q, h

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """q [E, N] for obs [N, O] and action [N, A]."""
        return self.features(obs, action)[0]

    def q1(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The first member only, q [N] (the actor's objective in TD3 uses Q1 alone)."""
        return self.q1_features(obs, action)[0]

    def q1_features(self, obs: torch.Tensor, action: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The first member's (q [N], phi [N, hidden[-1]]) for obs [N, O] and action [N, A]."""
        h = torch.cat((obs, action), dim=-1)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = F.relu(torch.addmm(b[0], h, w[0]))
        return torch.addmm(self.biases[-1][0], h, self.weights[-1][0]).squeeze(-1), h


class SquashedGaussianActor(nn.Module):
    """SAC's policy: a = tanh(u), u ~ N(mean(s), std(s)^2), one MLP with a [mean, log_std] head.

    `forward(obs)` is the deterministic action tanh(mean) (evaluation and probes), so the
    module stands in for `Actor` wherever a policy's action is asked for. Initialised as
    `Actor` (torch.nn.Linear's uniform); log_std is clamped to [log_std_min, log_std_max].
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256),
                 log_std_min: float = -20.0, log_std_max: float = 2.0,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        sizes = (obs_dim, *hidden, 2 * act_dim)
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        for layer in self.layers:
            _uniform_(layer.weight, layer.in_features, generator)
            _uniform_(layer.bias, layer.in_features, generator)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean [B, A], log_std [B, A]) of the pre-tanh Gaussian for obs [B, O]."""
        x = obs
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        mean, log_std = self.layers[-1](x).split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample: (action [B, A], log pi(action|obs) [B]) for obs [B, O] and
        standard normal noise [B, A]; the gradient flows through both."""
        mean, log_std = self.distribution(obs)
        u = mean + torch.exp(log_std) * noise
        return torch.tanh(u), tanh_gaussian_log_prob(u, mean, log_std)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mean(obs)): [B, O] -> [B, A]."""
        return torch.tanh(self.distribution(obs)[0])

    def act_one(self, obs: np.ndarray, eps: np.ndarray | None = None) -> np.ndarray:
        """tanh(mean(obs)), or with standard normal `eps` [act_dim] the sample
        tanh(mean + std * eps), for one observation [obs_dim] (`mlp_one`): [act_dim]."""
        head = mlp_one(self, obs)
        u = head[:self.act_dim]
        if eps is not None:
            log_std = np.clip(head[self.act_dim:], self.log_std_min, self.log_std_max)
            u = u + np.exp(log_std) * eps
        return np.tanh(u).astype(np.float32)


class TanhMLP(nn.Module):
    """obs [B, in] -> [B, out] through tanh hidden layers, as openai/baselines' ppo2 builds
    its policy and value networks: orthogonal weights with gain sqrt(2) (the last layer
    `out_gain`: 0.01 for the policy mean, 1 for the value), zero biases."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...] = (64, 64),
                 out_gain: float = 1.0, generator: torch.Generator | None = None):
        super().__init__()
        sizes = (in_dim, *hidden, out_dim)
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        with torch.no_grad():
            for i, layer in enumerate(self.layers):
                gain = out_gain if i == len(self.layers) - 1 else math.sqrt(2.0)
                nn.init.orthogonal_(layer.weight, gain, generator=generator)
                layer.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = torch.tanh(layer(x))
        return self.layers[-1](x)

    def forward_one(self, x: np.ndarray) -> np.ndarray:
        """`forward` of one input [in] -> [out] in numpy (`mlp_one`)."""
        return mlp_one(self, x, np.tanh)
