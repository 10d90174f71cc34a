"""Adam over one flat parameter vector.

Numerically the same update as `torch.optim.Adam` (Kingma & Ba, 2015, with bias
correction, no weight decay), but as five in-place vector operations with no per-tensor
Python loop, which matters when an update step is a few milliseconds. Tested against
`torch.optim.Adam` in tests/test_optim.py.
"""

from __future__ import annotations

import math

import torch


class FlatAdam:
    def __init__(self, params: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        if params.dim() != 1:
            raise ValueError("FlatAdam takes one flat parameter vector [P]")
        self.params = params
        self.lr, self.eps = float(lr), float(eps)
        self.beta1, self.beta2 = map(float, betas)
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self._denom = torch.empty_like(params)
        self.steps = 0

    def step_scalars(self) -> tuple[float, float]:
        """(-lr / (1 - beta1^t), sqrt(1 - beta2^t)) for the current step count t."""
        bias1 = 1.0 - self.beta1 ** self.steps
        return -self.lr / bias1, math.sqrt(1.0 - self.beta2 ** self.steps)

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        """Applies one Adam step for the gradient `grad` [P]."""
        self.steps += 1
        b1, b2 = self.beta1, self.beta2
        self.exp_avg.lerp_(grad, 1.0 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
        step_size, bias2_sqrt = self.step_scalars()
        torch.sqrt(self.exp_avg_sq, out=self._denom).div_(bias2_sqrt).add_(self.eps)
        self.params.addcdiv_(self.exp_avg, self._denom, value=step_size)

    def state_dict(self) -> dict:
        return {"exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone(),
                "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self.steps = int(state["steps"])
