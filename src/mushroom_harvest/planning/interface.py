"""The contract between the MPPI planner and whatever simulates its samples.

The planner never imports a physics engine. It hands a ``RolloutEnv`` a
batch of action sequences that all start from the *current master state* and gets back the
running cost of every sample at every step; the environment owns the state, the engine, the
cost terms (eq. 4-7) and any worker processes. The planner only discounts, weights and averages.

The uprooting task's action layout (``ACTION_NAMES``, the twist and grip bounds and noise) is
the task's, not the planner's: ``mushroom_harvest.task``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class RolloutEnv(Protocol):
    """A batch simulator the planner samples through.

    ``rollout(actions)`` with ``actions`` of shape (K, T, U) simulates each of the K sequences for
    T control steps from the current master state (the same start for every sample) and returns
    the running cost of each sample at each step, shape (K, T), in any units as long as lower is
    better. The planner applies the discount ``gamma^t`` itself, so the environment must not.
    A sample whose rollout failed may report ``inf`` or ``nan``; it then gets zero weight.
    ``actions`` arrives read-only and must not be modified; every value lies inside
    ``[action_low, action_high]`` (the planner clips before it calls).
    """

    @property
    def action_dim(self) -> int:
        """U, the number of action components."""
        ...

    @property
    def action_low(self) -> np.ndarray:
        """Lower bound of each action component, shape (U,)."""
        ...

    @property
    def action_high(self) -> np.ndarray:
        """Upper bound of each action component, shape (U,)."""
        ...

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        """Running costs (K, T) of the action sequences ``actions`` (K, T, U)."""
        ...

