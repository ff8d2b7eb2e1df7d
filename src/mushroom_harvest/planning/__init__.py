"""Uprooting planning: an engine-free MPPI planner behind the ``RolloutEnv`` interface."""

from .interface import ACTION_NAMES, RolloutEnv, twist_grip_bounds, twist_grip_sigma
from .mppi import MPPI, MppiResult, MppiSettings, MppiStats
from .sampling import GaussianSampler, HaltonSplineSampler, make_sampler

__all__ = ["ACTION_NAMES", "MPPI", "GaussianSampler", "HaltonSplineSampler", "MppiResult", "MppiSettings",
           "MppiStats", "RolloutEnv", "make_sampler", "twist_grip_bounds", "twist_grip_sigma"]
