"""Adam, without the multi-second import: ``torch.optim.Adam``'s update, operation for
operation.

``torch.optim.Optimizer.add_param_group`` (and ``zero_grad``, ``step``) are wrapped in
``torch._disable_dynamo``, which imports the compiler stack (``torch._dynamo``, sympy,
mpmath: 800 modules) on the first call: 2.3–4.3 s on this project's 2-core machine, once per
process — a tenth of an interactive fit. No option of the optimizer avoids the wrapper, so
this is the single-tensor Adam of torch 2.13 (``torch/optim/adam.py``, ``_single_tensor_adam``:
no weight decay, no amsgrad) written out; ``tests/test_fit.py`` checks that it moves the
weights bit for bit like ``torch.optim.Adam`` and that a fit never imports ``torch._dynamo``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor


class Adam:
    """Adam (Kingma & Ba 2015) on ``params``; ``lr`` may be changed between steps."""

    def __init__(
        self,
        params: Iterable[Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.steps = [0] * len(self.params)  # per tensor: a tensor without a gradient waits
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.beta1, self.beta2
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            g = p.grad
            self.steps[i] += 1
            t = float(self.steps[i])
            m, v = self.exp_avg[i], self.exp_avg_sq[i]
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            step_size = self.lr / (1 - b1**t)
            denom = (v.sqrt() / math.sqrt(1 - b2**t)).add_(self.eps)
            p.addcdiv_(m, denom, value=-step_size)
