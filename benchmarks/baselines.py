"""Behaviour cloning: the thesis' policy network fitted to the demonstrated actions (MSE).

The baseline every NOPG number is compared with: it shows what imitating the data gives,
so a better NOPG return means NOPG improved on its data rather than copying it.
"""

from __future__ import annotations

from nopg_cli.demos import Demos
from nopg_cli.policy import PolicyNet, clone_actions, make_policy
from nopg_cli.tasks import Task


def behaviour_cloning(
    demos: Demos, task: Task, seed: int = 0, epochs: int = 2000, lr: float = 1e-2
) -> PolicyNet:
    """A deterministic policy trained full-batch with Adam on ‖π(s) − a‖² over the demos."""
    low, high = task.action_bounds()
    net = make_policy("d", demos.observations, low, high, seed)
    clone = clone_actions(
        net, demos.observations, demos.actions, epochs, lr=lr, max_points=demos.n, seed=seed
    )
    return clone.eval()
