"""The task registry: named thesis tasks, or any gymnasium id with Box spaces.

A named task is a ``Task`` subclass decorated with ``@register("name")`` in a module of this
package; ``discover`` imports every such module, so adding a task is adding one file.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterable
from pathlib import Path

import gymnasium as gym

from nopg_cli.errors import NopgError
from nopg_cli.tasks.base import REGISTRY, KeyMap, PhasePlane, Task, register
from nopg_cli.tasks.gym_task import gym_task

NOT_TASKS = ("base", "gym_task")  # this package's modules that define no named task


def discover(package: str, paths: Iterable[str]) -> None:
    """Import every module of ``package`` (found on ``paths``) but ``NOT_TASKS``, so their
    ``@register`` decorators run."""
    for info in sorted(pkgutil.iter_modules(list(paths)), key=lambda m: m.name):
        if info.name not in NOT_TASKS:
            importlib.import_module(f"{package}.{info.name}")


discover(__name__, __path__)
TASKS = REGISTRY


def known_tasks() -> str:
    return ", ".join(TASKS) + ", or any gymnasium id with Box spaces"


def get_task(name: str, where: str | Path | None = None) -> Task:
    """The task called ``name``: a registered one, else a gymnasium id. ``where``: the
    file that names it, which an unknown name is reported against."""
    if name in TASKS:
        return TASKS[name]()
    if name in gym.registry:
        return gym_task(name)
    raise NopgError(f"unknown task {name!r}; known tasks: {known_tasks()}", where)


__all__ = ["TASKS", "KeyMap", "PhasePlane", "Task", "get_task", "known_tasks", "register"]
