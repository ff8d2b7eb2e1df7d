"""Uprooting planning: an engine-free MPPI planner behind the ``RolloutEnv`` interface."""

from .interface import RolloutEnv
from .mppi import MPPI, MppiResult, MppiSettings, MppiStats
from .sampling import GaussianSampler, HaltonSplineSampler, make_sampler

__all__ = ["MPPI", "GaussianSampler", "HaltonSplineSampler", "MppiResult", "MppiSettings",
           "MppiStats", "RolloutEnv", "make_sampler"]
