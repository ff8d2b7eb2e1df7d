"""The engine-free MPPI planner (planning/mppi.py, planning/sampling.py) on toy NumPy systems."""

from __future__ import annotations

import numpy as np
import pytest

from mushroom_harvest.config import Config, ConfigError
from mushroom_harvest.planning import MPPI, MppiSettings, RolloutEnv
from mushroom_harvest.planning.mppi import adapt_temperature, effective_sample_size, shift_plan
from mushroom_harvest.planning.sampling import GaussianSampler, HaltonSplineSampler, spline_basis

SAMPLERS = ("halton-spline", "gaussian")


class PointMasses:
    """A 2-D double integrator (acceleration commands, bounded); cost |p - goal|^2 + 0.1 |v|^2.

    ``rollout`` simulates K copies from the master state in one batch; ``step`` moves the master.
    """

    def __init__(self, start=(1.0, -0.5), goal=(0.0, 0.0), accel_max: float = 1.0, dt: float = 0.1) -> None:
        self.p = np.array(start, dtype=float)
        self.v = np.zeros(2)
        self.goal = np.array(goal, dtype=float)
        self.dt = dt
        self.action_dim = 2
        self.action_low = np.full(2, -accel_max)
        self.action_high = np.full(2, accel_max)

    def _cost(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.sum((p - self.goal) ** 2, axis=-1) + 0.1 * np.sum(v**2, axis=-1)

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        K, T, _ = actions.shape
        p, v = np.tile(self.p, (K, 1)), np.tile(self.v, (K, 1))
        costs = np.empty((K, T))
        for t in range(T):
            v = v + actions[:, t] * self.dt
            p = p + v * self.dt
            costs[:, t] = self._cost(p, v)
        return costs

    def step(self, action: np.ndarray) -> float:
        assert np.all(action >= self.action_low) and np.all(action <= self.action_high)
        self.v = self.v + action * self.dt
        self.p = self.p + self.v * self.dt
        return float(self._cost(self.p, self.v))

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.p - self.goal))


class StaticQuadratic:
    """1-D, no state: cost (u_t - u_star)^2 at every step; the optimum is u_star (or the bound)."""

    def __init__(self, u_star: float, low: float = -1.0, high: float = 1.0) -> None:
        self.u_star = u_star
        self.action_dim = 1
        self.action_low = np.array([low])
        self.action_high = np.array([high])

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        return (actions[..., 0] - self.u_star) ** 2


class Recording:
    """Wraps an environment and keeps every batch of actions and costs it saw."""

    def __init__(self, env) -> None:
        self.env = env
        self.actions: list[np.ndarray] = []
        self.costs: list[np.ndarray] = []

    action_dim = property(lambda self: self.env.action_dim)
    action_low = property(lambda self: self.env.action_low)
    action_high = property(lambda self: self.env.action_high)

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        assert not actions.flags.writeable, "the planner must hand out read-only actions"
        costs = self.env.rollout(actions)
        self.actions.append(actions.copy())
        self.costs.append(np.array(costs, dtype=float))
        return costs


def run_point_mass(sampling: str, seed: int, iterations: int = 60) -> tuple[PointMasses, float, list]:
    env = PointMasses()
    mppi = MPPI(MppiSettings(samples=60, horizon=20, sigma=(0.5, 0.5), sampling=sampling), seed=seed)
    total, results = 0.0, []
    for _ in range(iterations):
        result = mppi.update(env)
        results.append(result)
        total += env.step(result.action)
    return env, total, results


# ----------------------------------------------------------------------------- task performance

@pytest.mark.parametrize("sampling", SAMPLERS)
def test_drives_point_mass_to_goal_better_than_zero_or_random_control(sampling: str) -> None:
    start_distance = PointMasses().distance                      # 1.118 m
    zero = PointMasses()
    zero_total = sum(zero.step(np.zeros(2)) for _ in range(60))
    rng = np.random.default_rng(0)
    random_totals, random_final = [], []
    for _ in range(5):
        env = PointMasses()
        random_totals.append(sum(env.step(rng.uniform(-1, 1, 2)) for _ in range(60)))
        random_final.append(env.distance)
    for seed in range(3):
        env, total, _ = run_point_mass(sampling, seed)
        assert env.distance < 0.1 * start_distance, (seed, env.distance)
        assert env.distance < 0.2 * min(random_final)
        assert total < 0.5 * zero_total and total < 0.5 * min(random_totals), (total, zero_total, random_totals)


@pytest.mark.parametrize("sampling", SAMPLERS)
def test_known_optimum_and_bound_in_1d(sampling: str) -> None:
    sigma = 0.2
    for seed in range(3):
        # interior optimum u* = 0.3: the whole plan converges to it from 0 (1.5 sigma away)
        mppi = MPPI(MppiSettings(samples=60, horizon=20, sigma=(sigma,), sampling=sampling), seed=seed)
        env = StaticQuadratic(0.3)
        for _ in range(50):
            plan = mppi.update(env).plan[:, 0]
        assert np.mean(np.abs(plan - 0.3)) < 0.25 * sigma, (seed, plan)
        assert np.max(np.abs(plan - 0.3)) < 0.6 * sigma, (seed, plan)
        # optimum outside the bounds: from 5 sigma away the plan goes at least 80 % of the way to the
        # bound and never past it
        mppi = MPPI(MppiSettings(samples=60, horizon=20, sigma=(sigma,), sampling=sampling), seed=seed)
        env = StaticQuadratic(2.0, low=-1.0, high=1.0)
        for _ in range(50):
            plan = mppi.update(env).plan[:, 0]
            assert plan.max() <= 1.0
        assert np.mean(1.0 - plan) < 1.0 * sigma, (seed, plan)


# ----------------------------------------------------------------------------- the algorithm's steps

def test_zero_noise_and_previous_best_are_evaluated_and_mean_is_weighted_average() -> None:
    env = Recording(PointMasses())
    settings = MppiSettings(samples=30, horizon=12, sigma=(0.3, 0.3), discount=0.9)
    mppi = MPPI(settings, seed=3)
    results = []
    for _ in range(6):
        r = mppi.update(env)
        results.append(r)
        env.env.step(r.action)
    gamma_t = 0.9 ** np.arange(12)
    for i, r in enumerate(results):
        A, c = env.actions[i], env.costs[i]
        np.testing.assert_array_equal(r.actions, A)
        np.testing.assert_allclose(r.costs, c @ gamma_t, rtol=1e-12)
        w = np.exp(-(r.costs - r.costs.min()) / r.stats.beta)
        np.testing.assert_allclose(r.weights, w / w.sum(), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(r.plan, np.einsum("k,ktu->tu", r.weights, A), rtol=1e-12, atol=1e-15)
        assert r.stats.best_index == int(np.argmin(r.costs))
        if i == 0:
            np.testing.assert_array_equal(A[0], np.zeros((12, 2)))      # the initial mean
            continue
        prev = results[i - 1]
        np.testing.assert_array_equal(A[MPPI.ZERO_NOISE_INDEX], shift_plan(prev.plan))
        np.testing.assert_array_equal(A[MPPI.PREVIOUS_BEST_INDEX], shift_plan(prev.actions[prev.stats.best_index]))
        assert r.stats.cost_of_mean == pytest.approx(r.costs[0])
        # the other samples really are perturbed
        assert np.all(np.abs(A[2:] - A[0]).max(axis=(1, 2)) > 1e-3)


@pytest.mark.parametrize("t_hot", [0, 7, 19])
def test_discount_weights_a_cost_at_step_t_by_gamma_t(t_hot: int) -> None:
    class OneHot(StaticQuadratic):
        def rollout(self, actions):
            costs = np.zeros(actions.shape[:2])
            costs[:, t_hot] = 1.0 + actions[:, t_hot, 0] ** 2
            return costs

    env = Recording(OneHot(0.0))
    mppi = MPPI(MppiSettings(samples=20, horizon=20, sigma=(0.3,), discount=0.95), seed=0)
    for _ in range(2):
        r = mppi.update(env)
    expected = 0.95**t_hot * (1.0 + r.actions[:, t_hot, 0] ** 2)
    np.testing.assert_allclose(r.costs, expected, rtol=1e-12)


def test_ess_after_adaptation_lies_in_band() -> None:
    for sampling in SAMPLERS:
        _, _, results = run_point_mass(sampling, seed=0, iterations=40)
        for r in results:
            ess = effective_sample_size(r.weights)
            assert ess == pytest.approx(r.stats.ess)
            assert 0.1 * 60 <= ess <= 0.5 * 60, (sampling, r.stats)
    # the temperature rule on its own, over cost scales from 1e-8 to 1e8 and a bad starting beta
    rng = np.random.default_rng(0)
    for scale in (1e-8, 1.0, 1e8):
        for shape in ("uniform", "lognormal", "one outlier"):
            costs = {"uniform": rng.uniform(0, 1, 60), "lognormal": rng.lognormal(0, 2, 60),
                     "one outlier": np.r_[rng.uniform(0, 1, 59), 1e3]}[shape] * scale + 5.0 * scale
            for beta0 in (1e-12, 1.0, 1e12):
                beta, w, ess = adapt_temperature(costs, beta0, 6.0, 30.0)
                assert 6.0 <= ess <= 30.0, (scale, shape, beta0, ess)
                assert ess == pytest.approx(effective_sample_size(w))
    # in band already: the temperature is kept
    costs = rng.uniform(0, 1, 60)
    beta, _, ess = adapt_temperature(costs, 1.0, 6.0, 30.0)
    assert adapt_temperature(costs, beta, 6.0, 30.0)[0] == beta
    # all costs equal: uniform weights, nothing to adapt; a failed rollout gets weight 0
    beta, w, ess = adapt_temperature(np.full(10, 3.0), 1.0, 1.0, 5.0)
    np.testing.assert_allclose(w, 0.1)
    costs = rng.uniform(0, 1, 60)
    costs[[4, 9]] = [np.nan, np.inf]
    _, w, ess = adapt_temperature(costs, 1.0, 6.0, 30.0)
    assert w[4] == 0 and w[9] == 0 and 6.0 <= ess <= 30.0 and w.sum() == pytest.approx(1.0)


def test_actions_respect_asymmetric_bounds() -> None:
    class Bounded(StaticQuadratic):
        def __init__(self):
            self.action_dim = 3
            self.action_low = np.array([-0.1, 0.0, -2.0])
            self.action_high = np.array([0.1, 0.05, -1.0])

        def rollout(self, actions):
            return np.sum((actions - np.array([1.0, -1.0, 0.0])) ** 2, axis=-1)

    env = Recording(Bounded())
    mppi = MPPI(MppiSettings(samples=40, horizon=10, sigma=(0.5, 0.5, 0.5)), seed=0)
    for _ in range(10):
        r = mppi.update(env)
        assert np.all(r.plan >= env.action_low) and np.all(r.plan <= env.action_high)
        assert r.stats.clip_fraction > 0.2
    sent = np.stack(env.actions)
    assert np.all((sent >= env.action_low) & (sent <= env.action_high))
    # and it uses the room it has: the plan sits in the half of the box nearest the unreachable optimum
    centre = (env.action_low + env.action_high) / 2
    assert np.all(np.sign(r.plan.mean(axis=0) - centre) == [1, -1, 1]), r.plan.mean(axis=0)


@pytest.mark.parametrize("sampling", SAMPLERS)
def test_same_seed_same_actions_other_seed_other_actions(sampling: str) -> None:
    def executed(seed: int, mppi: MPPI | None = None) -> np.ndarray:
        env = PointMasses()
        mppi = mppi or MPPI(MppiSettings(samples=40, horizon=15, sigma=(0.5, 0.5), sampling=sampling), seed=seed)
        out = []
        for _ in range(8):
            a = mppi.command(env)
            env.step(a)
            out.append(a)
        return np.array(out)

    first = executed(7)
    np.testing.assert_array_equal(first, executed(7))
    assert not np.allclose(first, executed(8))
    mppi = MPPI(MppiSettings(samples=40, horizon=15, sigma=(0.5, 0.5), sampling=sampling), seed=7)
    executed(7, mppi)
    mppi.reset()
    np.testing.assert_array_equal(first, executed(7, mppi))


# ----------------------------------------------------------------------------- noise

def mean_sq_second_difference(noise: np.ndarray) -> float:
    return float(np.mean(np.diff(noise, n=2, axis=-2) ** 2))


def test_halton_spline_noise_is_smooth_unit_gaussian_and_cycles() -> None:
    halton = HaltonSplineSampler(60, 20, 7, seed=0, knot_scale=2, degree=3, pool_blocks=16)
    white = GaussianSampler(60, 20, 7, seed=0)
    blocks = np.stack([halton.sample() for _ in range(16)])      # (16, K, T, U): one whole cycle
    white_blocks = np.stack([white.sample() for _ in range(16)])
    # same variance, far smoother: white noise has E[(d2 x)^2] = 6 var
    assert mean_sq_second_difference(white_blocks) == pytest.approx(6.0, rel=0.05)
    assert mean_sq_second_difference(blocks) < 0.1 * mean_sq_second_difference(white_blocks)
    # zero mean, unit std per action dimension and per step over the cycle, per dim in each block
    assert np.all(np.abs(blocks.mean(axis=(0, 1, 2))) < 0.05)
    np.testing.assert_allclose(blocks.std(axis=(0, 1, 2)), 1.0, rtol=0.1)
    np.testing.assert_allclose(blocks.std(axis=(0, 1, 3)), 1.0, rtol=0.1)
    for block in blocks:
        np.testing.assert_allclose(block.std(axis=(0, 1)), 1.0, rtol=0.1)
    # the blocks differ, the cycle repeats, reset starts over
    assert not np.allclose(blocks[0], blocks[1])
    np.testing.assert_array_equal(halton.sample(), blocks[0])
    halton.reset()
    np.testing.assert_array_equal(halton.sample(), blocks[0])
    # the seed changes the scramble
    assert not np.allclose(HaltonSplineSampler(60, 20, 7, seed=1).sample(), blocks[0])


def test_spline_basis_is_a_smoothing_of_the_knots() -> None:
    B = spline_basis(20, 10, 3)
    assert B.shape == (20, 10)
    np.testing.assert_allclose(np.linalg.norm(B, axis=1), 1.0)   # unit variance at every step
    assert np.all(B >= 0)                                         # B-spline: non-negative weights
    assert B[0, 0] == pytest.approx(1.0) and B[-1, -1] == pytest.approx(1.0)   # clamped ends
    # constant knots give a constant (up to the per-row normalisation, which is smooth)
    assert np.ptp(B @ np.ones(10)) < 0.6
    np.testing.assert_allclose(spline_basis(5, 1, 3), 1.0)         # one knot: constant noise


def test_planner_noise_has_the_requested_per_dimension_std() -> None:
    """Through the planner: deviations of the samples from the mean have std sigma, per dimension."""
    class Wide(StaticQuadratic):
        def __init__(self):
            self.action_dim = 7
            self.action_low = np.full(7, -100.0)
            self.action_high = np.full(7, 100.0)

        def rollout(self, actions):
            return np.zeros(actions.shape[:2])

    sigma = MppiSettings.from_config(Config().mppi).sigma
    for sampling in SAMPLERS:
        env = Recording(Wide())
        mppi = MPPI(MppiSettings.from_config(Config().mppi, sampling=sampling), seed=0)
        for _ in range(8):
            mppi.update(env)
        dev = np.concatenate([A[2:] - A[0] for A in env.actions])
        np.testing.assert_allclose(dev.std(axis=(0, 1)), sigma, rtol=0.1)


# ----------------------------------------------------------------------------- settings and interface

def test_settings_from_config_and_validation() -> None:
    cfg = Config().mppi
    s = MppiSettings.from_config(cfg)
    assert (s.samples, s.horizon, s.sampling, s.discount) == (60, 20, "halton-spline", 0.95)
    assert s.sigma == (0.1,) * 6 + (0.05,) and s.action_dim == 7
    assert MppiSettings.from_config(cfg, sigma_is_variance=True).sigma[0] == pytest.approx(0.1**0.5)
    assert MppiSettings.from_config(cfg, knot_scale=4).knot_scale == 4
    for bad in ({"ess_band": (0.5, 0.1)}, {"discount": 0.0}, {"sigma": (-1.0,)}, {"samples": 0},
                {"sampling": "sobol"}, {"nonsense": 1}):
        with pytest.raises(ConfigError):
            MppiSettings.from_config(cfg, **bad)
    with pytest.raises(ValueError, match="action dims"):
        MPPI(MppiSettings(sigma=(0.1,))).update(PointMasses())
    assert isinstance(PointMasses(), RolloutEnv)


def test_failed_rollouts_get_no_weight() -> None:
    class Flaky(StaticQuadratic):
        def rollout(self, actions):
            costs = super().rollout(actions)
            costs[3:6, 4] = np.nan
            return costs

    r = MPPI(MppiSettings(samples=20, horizon=10, sigma=(0.2,)), seed=0).update(Flaky(0.3))
    assert r.stats.n_invalid == 3 and np.all(r.weights[3:6] == 0) and np.all(np.isfinite(r.plan))

    class Broken(StaticQuadratic):
        def rollout(self, actions):
            return np.full(actions.shape[:2], np.inf)

    with pytest.raises(RuntimeError, match="non-finite"):
        MPPI(MppiSettings(samples=5, horizon=4, sigma=(0.2,)), seed=0).update(Broken(0.0))


def test_step_limit_bounds_every_change_including_from_the_executed_action() -> None:
    max_step = np.array([0.2, 0.15])
    env = Recording(PointMasses())
    mppi = MPPI(MppiSettings(samples=40, horizon=15, sigma=(0.5, 0.5), max_step=tuple(max_step)), seed=0)
    executed = [np.zeros(2)]                        # the initial plan's first row is in force at the start
    largest = np.zeros(2)
    for _ in range(60):
        previous = mppi.previous_action.copy()
        np.testing.assert_array_equal(previous, executed[-1])
        r = mppi.update(env)
        sent = env.actions[-1]
        steps = np.diff(np.concatenate([np.broadcast_to(previous, (40, 1, 2)), sent], axis=1), axis=1)
        assert np.all(np.abs(steps) <= max_step + 1e-12)
        largest = np.maximum(largest, np.abs(steps).max(axis=(0, 1)))
        assert np.all(np.abs(np.diff(np.vstack([previous, r.plan]), axis=0)) <= max_step + 1e-12)
        assert np.all(np.abs(sent) <= 1.0)
        env.env.step(r.action)
        executed.append(r.action)
    # the limit really binds on the samples (sigma 0.5 would change an action by ~0.5 per step) and
    # the point mass still reaches the goal in 6 s (a much tighter limit needs a longer horizon than
    # 1.5 s to brake in time: the plan overshoots)
    np.testing.assert_allclose(largest, max_step)
    assert env.env.distance < 0.1 * PointMasses().distance
