"""NOPG-D's gradient on the appendix-B LQR against the true gradient of its return.

Appendix B's settings: 100 trajectories × 30 steps, each with a fixed gain
K = K_init + ε·𝟙𝟙ᵀ, ε ~ N(0, 1) (the task's scripted source), γ = 0.9, k = 5 entries per row,
a diagonal linear policy u = diag(k₁, k₂)x, bandwidths chosen automatically as in ``fit``.
The appendix' K_init = diag(0.7, −0.7) makes A + BK unstable with the matrices as printed
(spectral radius 1.27: the true discounted return is −∞ and the states reach ~10³ in 30
steps), so the behaviour here is centred on the stabilising diag(−6, −3) instead.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nopg_cli.tasks.lqr as lqr_task
from nopg_cli.envs.lqr import lqr_return_torch
from nopg_cli.fit import FitConfig, prepare
from nopg_cli.nopg.objective import evaluate
from nopg_cli.nopg.variants import VARIANTS
from nopg_cli.record.headless import in_memory
from nopg_cli.tasks import get_task

K_BEHAVIOUR = lqr_task.K_INIT  # the scripted source's mean gain


def lqr_demos(tmp_path, seed):
    task = get_task("lqr")
    return in_memory(task, "script", seed, 0.0, episodes=100), task


@pytest.mark.slow  # three 3 000-transition fits and their gradients (about 100 s)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nopg_d_gradient_points_like_the_true_one(tmp_path, seed):
    demos, task = lqr_demos(tmp_path, seed)
    assert demos.n == 3000
    # The thesis' estimator (Eq. 34's model): the pessimistic one adds the pull back into the
    # data's support, which on these data is dominated by their edge (a trajectory whose
    # gain diverged makes V_halt −3552 against q ≈ −1), and so no longer estimates this.
    cfg = FitConfig(k=5, mc_mu0=1, pessimism=0.0, gradient="exact")
    prep = prepare(demos, task, cfg, np.random.default_rng(seed))
    assert prep.gamma == 0.9
    gains = torch.tensor(np.diag(K_BEHAVIOUR).copy(), requires_grad=True)
    act_next = (prep.next_states * gains).unsqueeze(1)
    act_mu0 = (prep.mu0_states * gains).unsqueeze(1)
    ev = evaluate(prep.model, VARIANTS["d"], act_next, act_mu0, k=5)
    (g_nopg,) = torch.autograd.grad(ev.surrogate, gains)

    true_gains = gains.detach().clone().requires_grad_(True)
    (g_true,) = torch.autograd.grad(lqr_return_torch(torch.diag(true_gains)), true_gains)
    cosine = float(g_nopg @ g_true / (g_nopg.norm() * g_true.norm()))
    assert cosine >= 0.9, (cosine, g_nopg, g_true)
    # The model's return is close to the truth too.
    truth = float(lqr_return_torch(torch.diag(true_gains)).detach())
    assert ev.j_hat == pytest.approx(truth, rel=0.1)
