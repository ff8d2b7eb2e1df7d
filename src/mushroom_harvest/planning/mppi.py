"""Model Predictive Path Integral control, engine-free, after tud-airlab's mppi_torch "halton-spline".

One update (paper section III-B; the reference implementation mppi_torch, "halton-spline"):

1. shift the previous mean plan one step, repeating its last action (so is the previous best);
2. draw standard noise (K, T, U) from the sampler (``sampling.py``);
3. sample 0 gets zero noise (it *is* the current mean), sample 1 is the previous iteration's best
   sequence, shifted like the mean (mppi_torch keeps it unshifted, a step out of phase);
4. scale the noise by the per-dimension standard deviation ``sigma`` and add the mean; clip every
   action to the environment's bounds and, if ``max_step`` is set, limit the change between
   consecutive actions (an acceleration bound: ``max_step = max_accel * control_dt``), starting from
   the action executed last (``previous_action``);
5. roll all K sequences out through the ``RolloutEnv``; discounted cost ``S_k = sum_t gamma^t c_kt``
   with t = 0 for the first step;
6. weights ``w_k = exp(-(S_k - min S) / beta) / sum(...)``; the temperature beta is adapted so that
   the effective sample size ``ESS = 1 / sum w_k^2`` stays inside ``ess_band * K`` (``adapt_temperature``);
7. new mean = ``sum_k w_k A_k``, the weighted average of the evaluated (clipped) sequences, which
   therefore stays inside the bounds and the step limit, both convex (mppi_torch's step size 1).

``sigma`` is a standard deviation, as ``config.MppiConfig`` documents. mppi_torch reads its
``noise_sigma`` as a covariance; read that way Table III's 0.1 would be a std of 0.32 m/s, three
times the gentle-picking speed bound, so most samples would sit on the clip.
``MppiSettings.from_config(..., sigma_is_variance=True)`` gives that reading for comparison.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import ConfigError, MppiConfig
from ..task import twist_grip_sigma
from .interface import RolloutEnv
from .sampling import SAMPLING_METHODS, NoiseSampler, make_sampler


@dataclass(frozen=True)
class MppiSettings:
    """Everything the planner needs; ``from_config`` fills the paper's values from ``MppiConfig``."""

    samples: int = 60                                   # K (Table III)
    horizon: int = 20                                   # T, control steps (Table III)
    sampling: str = "halton-spline"                     # one of SAMPLING_METHODS
    sigma: tuple[float, ...] = (0.1,) * 6 + (0.05,)     # noise std per action dim, [diag(0.1), 0.05]
    discount: float = 0.95                              # gamma of S_k = sum_t gamma^t c_kt (Table III)
    knot_scale: int = 2                                 # spline knots = T // knot_scale (mppi_torch: 2)
    spline_degree: int = 3                              # B-spline degree of the noise (mppi_torch: 1)
    halton_blocks: int = 16                             # K-sample blocks of Halton noise, cycled
    ess_band: tuple[float, float] = (0.1, 0.5)          # ESS kept within these fractions of K
    initial_beta: float = 1.0                           # temperature before the first adaptation
    max_step: tuple[float, ...] | None = None           # max |a_t - a_(t-1)| per action dim, or None

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma", tuple(float(s) for s in self.sigma))
        object.__setattr__(self, "ess_band", tuple(float(b) for b in self.ess_band))
        if self.max_step is not None:
            object.__setattr__(self, "max_step", tuple(float(m) for m in self.max_step))
        checks = [
            (self.samples >= 1, "samples", "must be >= 1"),
            (self.horizon >= 1, "horizon", "must be >= 1"),
            (self.sampling in SAMPLING_METHODS, "sampling", f"must be one of {', '.join(SAMPLING_METHODS)}"),
            (len(self.sigma) >= 1 and all(math.isfinite(s) and s >= 0 for s in self.sigma), "sigma",
             "must be a non-empty list of finite values >= 0"),
            (0.0 < self.discount <= 1.0, "discount", "must satisfy 0 < x <= 1"),
            (self.knot_scale >= 1, "knot_scale", "must be >= 1"),
            (0 <= self.spline_degree <= 5, "spline_degree", "must satisfy 0 <= x <= 5"),
            (self.halton_blocks >= 1, "halton_blocks", "must be >= 1"),
            (len(self.ess_band) == 2 and 0.0 < self.ess_band[0] < self.ess_band[1] <= 1.0, "ess_band",
             "must be [lo, hi] with 0 < lo < hi <= 1"),
            (math.isfinite(self.initial_beta) and self.initial_beta > 0, "initial_beta", "must be > 0"),
            (self.max_step is None or (len(self.max_step) == len(self.sigma) and all(m > 0 for m in self.max_step)),
             "max_step", "must be None or one value > 0 (inf: unlimited) per action dim"),
        ]
        for ok, key, problem in checks:
            if not ok:
                raise ConfigError(f"mppi.{key} = {getattr(self, key)!r}: {problem}")

    @property
    def action_dim(self) -> int:
        return len(self.sigma)

    @classmethod
    def from_config(cls, cfg: MppiConfig, sigma_is_variance: bool = False, **overrides: object) -> MppiSettings:
        """Settings from the configuration's ``mppi`` section (twist + grip action space), plus overrides.

        ``sigma`` defaults to ``[sigma_twist] * 6 + [sigma_grip]`` (``twist_grip_sigma``), read as a std;
        ``sigma_is_variance=True`` takes its square root instead (mppi_torch's reading).
        """
        values: dict[str, Any] = {"samples": cfg.samples, "horizon": cfg.horizon, "sampling": cfg.sampling,
                                     "sigma": tuple(twist_grip_sigma(cfg)), "discount": cfg.discount}
        # Fields that may join MppiConfig later; taken from it once they are there.
        for name in ("knot_scale", "spline_degree", "halton_blocks", "initial_beta"):
            if hasattr(cfg, name):
                values[name] = getattr(cfg, name)
        if hasattr(cfg, "ess_min_fraction") and hasattr(cfg, "ess_max_fraction"):
            values["ess_band"] = (cfg.ess_min_fraction, cfg.ess_max_fraction)
        known = {f.name for f in dataclasses.fields(cls)}
        for key in overrides:
            if key not in known:
                raise ConfigError(f"mppi.{key}: unknown setting (allowed: {', '.join(sorted(known))})")
        values.update(overrides)
        if sigma_is_variance:
            values["sigma"] = tuple(math.sqrt(float(s)) for s in values["sigma"])
        return cls(**values)


@dataclass(frozen=True)
class MppiStats:
    """Diagnostics of one update. Costs are discounted totals S_k; times in seconds."""

    iteration: int          # 0 for the first update after construction or reset
    cost_min: float         # min_k S_k
    cost_mean: float        # mean of the finite S_k
    cost_of_mean: float     # S of the zero-noise sample (the shifted previous mean)
    ess: float              # effective sample size 1 / sum w^2 after adaptation
    beta: float             # temperature used for the weights
    best_index: int         # argmin_k S_k
    n_invalid: int          # samples whose cost was not finite (weight 0)
    clip_fraction: float    # share of sampled action components that hit a bound
    sample_s: float         # drawing the noise
    env_s: float            # inside env.rollout
    arithmetic_s: float     # everything else the planner did
    total_s: float


@dataclass(frozen=True)
class MppiResult:
    """What one update produced. ``action`` is ``plan[0]``, the step to execute now."""

    action: np.ndarray      # (U,)
    plan: np.ndarray        # (T, U) new mean
    actions: np.ndarray     # (K, T, U) the sequences evaluated (read-only)
    costs: np.ndarray       # (K,) discounted totals S_k
    weights: np.ndarray     # (K,) normalised weights
    stats: MppiStats


def exp_weights(costs: np.ndarray, beta: float) -> np.ndarray:
    """Normalised ``exp(-(S - min S) / beta)``; non-finite costs get weight 0."""
    valid = np.isfinite(costs)
    rel = np.where(valid, costs - np.min(costs[valid]), np.inf)
    w = np.exp(-rel / beta)
    return w / w.sum()


def effective_sample_size(w: np.ndarray) -> float:
    """ESS = 1 / sum w^2 of normalised weights (1: one sample counts; K: all count equally)."""
    return float(1.0 / np.dot(w, w))


def adapt_temperature(costs: np.ndarray, beta: float, ess_low: float, ess_high: float,
                      grid: int = 64) -> tuple[float, np.ndarray, float]:
    """Temperature, weights and ESS for one update, keeping ESS inside [ess_low, ess_high].

    Rule: keep ``beta`` while it gives an ESS inside the band (the temperature then moves only
    when it must, unlike mppi_torch's fixed x0.9 / x1.2 steps on ``sum exp``). Otherwise solve for
    the beta whose ESS is the band's geometric centre ``sqrt(ess_low * ess_high)``: ESS grows
    monotonically with beta (from the number of samples tied at the minimum as beta -> 0 to the
    number of valid samples as beta -> inf), so a log-spaced grid from ``min gap / 50`` to
    ``max gap * 1000`` followed by a second grid between the best point's neighbours finds it,
    vectorised, whatever the scale of the costs. Where the centre cannot be reached (all costs
    equal, or too many ties at the minimum) the closest achievable ESS is taken.
    """
    w = exp_weights(costs, beta)
    ess = effective_sample_size(w)
    if ess_low <= ess <= ess_high:
        return beta, w, ess
    valid = np.isfinite(costs)
    rel = np.where(valid, costs - np.min(costs[valid]), np.inf)
    gaps = rel[valid & (rel > 0)]
    if gaps.size == 0:  # every valid cost equal: the weights are uniform at any temperature
        return beta, w, ess
    target = math.sqrt(ess_low * ess_high)
    lo, hi = math.log(gaps.min() / 50.0), math.log(gaps.max() * 1e3)
    for _ in range(2):
        betas = np.exp(np.linspace(lo, hi, grid))
        W = np.exp(-rel[None, :] / betas[:, None])
        W /= W.sum(axis=1, keepdims=True)
        E = 1.0 / np.einsum("gk,gk->g", W, W)
        j = int(np.argmin(np.abs(np.log(E / target))))
        lo, hi = math.log(betas[max(j - 1, 0)]), math.log(betas[min(j + 1, grid - 1)])
    return float(betas[j]), W[j], float(E[j])


def limit_steps(actions: np.ndarray, previous: np.ndarray, max_step: np.ndarray) -> None:
    """Clamp, in place, each action of (K, T, U) to within ``max_step`` of the one before it.

    ``previous`` (U,) is the action in force before step 0. Sequential in time, batched over K.
    An action and its predecessor both inside a box stay inside it (the clamp moves towards the
    predecessor), so box bounds applied first still hold.
    """
    prev = np.broadcast_to(previous, actions[:, 0].shape)
    for t in range(actions.shape[1]):
        np.clip(actions[:, t], prev - max_step, prev + max_step, out=actions[:, t])
        prev = actions[:, t]


def shift_plan(plan: np.ndarray) -> np.ndarray:
    """The plan one step later: drop the first action, repeat the last (step 1)."""
    return np.concatenate([plan[1:], plan[-1:]], axis=0)


class MPPI:
    """The planner. ``command(env)`` returns the action to execute now; ``update(env)`` everything.

    Deterministic: the same settings, seed, initial plan and environment give the same actions.
    """

    ZERO_NOISE_INDEX = 0
    PREVIOUS_BEST_INDEX = 1

    def __init__(self, settings: MppiSettings | None = None, seed: int = 0,
                 initial_plan: np.ndarray | None = None) -> None:
        self.settings = settings or MppiSettings()
        self.seed = seed
        s = self.settings
        self.sigma = np.asarray(s.sigma, dtype=float)
        self.sampler: NoiseSampler = make_sampler(s.sampling, s.samples, s.horizon, s.action_dim, seed,
                                                  s.knot_scale, s.spline_degree, s.halton_blocks)
        self.gamma_seq = s.discount ** np.arange(s.horizon)     # gamma^t, t = 0..T-1
        self.max_step = None if s.max_step is None else np.asarray(s.max_step, dtype=float)
        self._initial_plan = self._as_plan(initial_plan)
        self.reset()

    def _as_plan(self, plan: np.ndarray | None) -> np.ndarray:
        T, U = self.settings.horizon, self.settings.action_dim
        if plan is None:
            return np.zeros((T, U))
        plan = np.asarray(plan, dtype=float)
        if plan.shape == (U,):
            return np.tile(plan, (T, 1))
        if plan.shape != (T, U):
            raise ValueError(f"initial plan must have shape ({U},) or ({T}, {U}), got {plan.shape}")
        return plan.copy()

    def reset(self, initial_plan: np.ndarray | None = None) -> None:
        """Forget the plan, the best sample, the temperature and the noise stream.

        The action taken to be in force before the first update (the start of the step limit) is
        the initial plan's first row; ``previous_action`` may be set by hand whenever the action
        executed differs from the one ``update`` returned.
        """
        if initial_plan is not None:
            self._initial_plan = self._as_plan(initial_plan)
        self.mean = self._initial_plan.copy()
        self.previous_action = self._initial_plan[0].copy()
        self.best: np.ndarray | None = None
        self.beta = self.settings.initial_beta
        self.iteration = 0
        self.sampler.reset()

    @property
    def plan(self) -> np.ndarray:
        """The current mean action sequence (T, U)."""
        return self.mean.copy()

    def command(self, env: RolloutEnv) -> np.ndarray:
        """One MPPI update against ``env``; the first action of the new plan."""
        return self.update(env).action

    def update(self, env: RolloutEnv) -> MppiResult:
        """One MPPI update (steps 1-7 of the module docstring) against ``env``."""
        t_start = time.perf_counter()
        s = self.settings
        K, T, U = s.samples, s.horizon, s.action_dim
        low, high = self._bounds(env)

        if self.iteration > 0:                                                   # 1. shift
            self.mean = shift_plan(self.mean)
            if self.best is not None:
                self.best = shift_plan(self.best)
        mean = np.clip(self.mean, low, high)

        t0 = time.perf_counter()
        noise = self.sampler.sample()                                            # 2. noise
        sample_s = time.perf_counter() - t0
        if noise.shape != (K, T, U):
            raise ValueError(f"sampler returned noise of shape {noise.shape}, expected {(K, T, U)}")

        actions = mean[None] + noise * self.sigma                                # 4. scale
        clipped = (actions < low) | (actions > high)
        np.clip(actions, low, high, out=actions)
        actions[self.ZERO_NOISE_INDEX] = mean                                    # 3. keep mean, best
        if self.best is not None and K > self.PREVIOUS_BEST_INDEX:
            actions[self.PREVIOUS_BEST_INDEX] = np.clip(self.best, low, high)
        if self.max_step is not None:
            limit_steps(actions, np.clip(self.previous_action, low, high), self.max_step)
        actions.flags.writeable = False

        t0 = time.perf_counter()
        step_costs = np.asarray(env.rollout(actions), dtype=float)                # 5. roll out
        env_s = time.perf_counter() - t0
        if step_costs.shape != (K, T):
            raise ValueError(f"env.rollout returned costs of shape {step_costs.shape}, expected {(K, T)}")

        costs = step_costs @ self.gamma_seq                                      # S_k = sum_t gamma^t c_kt
        valid = np.isfinite(costs)
        if not valid.any():
            raise RuntimeError(f"MPPI update {self.iteration}: all {K} rollouts returned non-finite costs")
        lo, hi = s.ess_band
        self.beta, weights, ess = adapt_temperature(costs, self.beta, lo * K, hi * K)   # 6. weights
        self.mean = np.tensordot(weights, actions, axes=1)                       # 7. weighted mean
        best_index = int(np.argmin(np.where(valid, costs, np.inf)))
        self.best = actions[best_index].copy()

        total_s = time.perf_counter() - t_start
        stats = MppiStats(
            iteration=self.iteration, cost_min=float(costs[best_index]), cost_mean=float(costs[valid].mean()),
            cost_of_mean=float(costs[self.ZERO_NOISE_INDEX]), ess=ess, beta=self.beta, best_index=best_index,
            n_invalid=int(K - valid.sum()), clip_fraction=float(clipped.mean()), sample_s=sample_s,
            env_s=env_s, arithmetic_s=total_s - sample_s - env_s, total_s=total_s)
        self.iteration += 1
        plan = self.mean.copy()
        self.previous_action = plan[0].copy()
        return MppiResult(action=plan[0].copy(), plan=plan, actions=actions, costs=costs, weights=weights,
                          stats=stats)

    def _bounds(self, env: RolloutEnv) -> tuple[np.ndarray, np.ndarray]:
        U = self.settings.action_dim
        if env.action_dim != U:
            raise ValueError(f"env has {env.action_dim} action dims, the planner's sigma has {U}")
        low = np.broadcast_to(np.asarray(env.action_low, dtype=float), (U,))
        high = np.broadcast_to(np.asarray(env.action_high, dtype=float), (U,))
        if np.any(low > high):
            raise ValueError(f"env action bounds are empty: low {low} > high {high}")
        return low, high
