"""The preference condition lives in LeRobot's own ``task`` field.

A sample belongs to the preference branch iff its task string starts with the condition token
(``"[cfg] pick up the cube"``); the unconditional branch uses the original prompt. Datasets
therefore carry the branch in a field every LeRobot tool shows and keeps.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

# Batch key the policy adds for its backbone (never stored in datasets; not `observation.*`).
CONDITION_KEY = "prefpi.condition"


def is_conditioned(task: str, token: str) -> bool:
    """True when ``task`` is a preference-branch prompt (starts with ``token``)."""
    return task.lstrip().startswith(token)


def add_condition(task: str, token: str) -> str:
    """``"[cfg] " + task`` (idempotent)."""
    return task if is_conditioned(task, token) else f"{token} {task}"


def strip_condition(task: str, token: str) -> str:
    """The original prompt of a (possibly) conditioned task string."""
    stripped = task.lstrip()
    return stripped[len(token) :].lstrip() if stripped.startswith(token) else task


def condition_from_tasks(tasks: Sequence[str] | str, token: str, device: torch.device | str = "cpu") -> Tensor:
    """Per-sample branch indices, (B,) long: 1 = preference branch, 0 = unconditional."""
    if isinstance(tasks, str):
        tasks = [tasks]
    if not all(isinstance(t, str) for t in tasks):
        raise ValueError(
            f"`task` must be a list of strings (one prompt per sample), got {[type(t).__name__ for t in tasks][:4]}."
        )
    return torch.tensor([int(is_conditioned(t, token)) for t in tasks], dtype=torch.long, device=device)
