"""The contract between the MPPI planner and whatever simulates its samples.

The planner never imports a physics engine (DESIGN.md section 2). It hands a ``RolloutEnv`` a
batch of action sequences that all start from the *current master state* and gets back the
running cost of every sample at every step; the environment owns the state, the engine, the
cost terms (eq. 4-7) and any worker processes. The planner only discounts, weights and averages.

Action space of the uprooting planner (U = 7, ``ACTION_NAMES``): the gripper's twist (in the frame
the environment documents), linear velocity ``(vx, vy, vz)`` in m/s and angular velocity ``(wx, wy, wz)`` in rad/s,
followed by one grip command in the environment's own units (for instance a target total finger
force). Table III's sampling noise ``[diag(0.1), 0.05]`` maps onto it as a per-dimension standard
deviation: 0.1 on each of the six twist components and 0.05 on the grip (``twist_grip_sigma``).
The twist bounds are the gentle-picking speed limits of ``MppiConfig`` (``twist_grip_bounds``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..config import MppiConfig

#: Names of the uprooting planner's action dimensions, in order.
ACTION_NAMES: tuple[str, ...] = ("vx", "vy", "vz", "wx", "wy", "wz", "grip")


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


def twist_grip_sigma(cfg: MppiConfig) -> np.ndarray:
    """Per-dimension noise std (7,) for the twist + grip action space: ``[diag(0.1), 0.05]``."""
    return np.array([cfg.sigma_twist] * 6 + [cfg.sigma_grip], dtype=float)


def twist_grip_bounds(cfg: MppiConfig, grip_low: float, grip_high: float) -> tuple[np.ndarray, np.ndarray]:
    """Action bounds (low, high), each (7,): the configured speed limits and the given grip range."""
    lin, ang = cfg.max_linear_speed_m_s, cfg.max_angular_speed_rad_s
    high = np.array([lin, lin, lin, ang, ang, ang, grip_high], dtype=float)
    low = np.array([-lin, -lin, -lin, -ang, -ang, -ang, grip_low], dtype=float)
    if not grip_low < grip_high:
        raise ValueError(f"grip range [{grip_low}, {grip_high}] is empty")
    return low, high
