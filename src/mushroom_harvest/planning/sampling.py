"""Exploration noise for MPPI: "halton-spline" (after tud-airlab's mppi_torch) and plain Gaussian.

Every sampler returns *standard* noise, shape (K, T, U), zero mean and unit variance in every
component at every step; the planner multiplies it by the per-dimension standard deviation.

Halton-spline, as mppi_torch does it, with two deliberate changes:

1. Knot values: a scrambled Halton sequence (``scipy.stats.qmc.Halton``, seeded) over
   ``n_knots * U`` dimensions, mapped to standard Gaussians with ``sqrt(2) erfinv(2 u - 1)``.
   Scrambled, because the unscrambled sequence starts at u = 0 (an infinite Gaussian) and its
   high-base dimensions are strongly correlated for the first few hundred points. The points are
   generated once, for ``pool_blocks`` blocks of K samples, and the blocks are cycled, one per
   update (mppi_torch reuses a single block forever).
2. Smoothing: the knots are the control points of a clamped B-spline of ``degree`` over the
   horizon, ``n_knots = max(1, T // knot_scale)`` (mppi_torch: knot_scale 2, degree 1 through
   ``splrep`` per sample and action). The spline is linear in its knots, so the whole smoothing is
   one precomputed (T x n_knots) basis matrix from ``BSpline.design_matrix``; with the pool fixed,
   the smoothed pool itself is computed once and an update only copies a block (``splrep`` per
   sample per iteration costs 12-18 ms, measured here). Each row of the basis is scaled to
   unit norm, so that with independent unit knots every step has exactly unit variance (a raw
   B-spline averages its knots and would shrink the std between them to ~0.65).
   Degree 1 reproduces mppi_torch's piecewise-linear noise; the default 3 is smoother.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy.interpolate import BSpline
from scipy.special import erfinv
from scipy.stats import qmc

SAMPLING_METHODS: tuple[str, ...] = ("halton-spline", "gaussian")


class NoiseSampler(Protocol):
    """Source of standard exploration noise for K samples over T steps and U action dims."""

    samples: int
    horizon: int
    action_dim: int

    def sample(self) -> np.ndarray:
        """A fresh (K, T, U) array of zero-mean, unit-variance noise."""
        ...

    def reset(self) -> None:
        """Start the noise stream over, so the same calls give the same noise again."""
        ...


def spline_basis(horizon: int, n_knots: int, degree: int = 3) -> np.ndarray:
    """Basis (T, n_knots) mapping knot values to a smooth curve at steps 0..T-1, unit-norm rows.

    The knots are the control points of a clamped uniform B-spline spanning the horizon; the degree
    is lowered to ``n_knots - 1`` when there are too few knots. One knot gives a constant.
    """
    if horizon < 1 or n_knots < 1:
        raise ValueError(f"spline_basis needs horizon >= 1 and n_knots >= 1, got {horizon}, {n_knots}")
    if n_knots == 1 or horizon == 1:
        return np.full((horizon, n_knots), 1.0 / np.sqrt(n_knots))
    k = min(degree, n_knots - 1)
    t_end = float(horizon - 1)
    inner = np.linspace(0.0, t_end, n_knots - k + 1)
    knot_vector = np.concatenate([np.zeros(k), inner, np.full(k, t_end)])
    steps = np.arange(horizon, dtype=float)
    basis = BSpline.design_matrix(steps, knot_vector, k).toarray()
    return basis / np.linalg.norm(basis, axis=1, keepdims=True)


def gaussian_halton(n: int, dims: int, seed: int, scramble: bool = True) -> np.ndarray:
    """``n`` points of a seeded Halton sequence in ``dims`` dimensions as standard Gaussians (n, dims)."""
    try:
        engine = qmc.Halton(dims, scramble=scramble, rng=seed)
    except TypeError:  # scipy < 1.15 names the argument ``seed``
        engine = qmc.Halton(dims, scramble=scramble, seed=seed)
    u = engine.random(n)
    eps = 1e-12  # keep erfinv finite should a point fall on 0 (always the first unscrambled one)
    return np.sqrt(2.0) * erfinv(2.0 * np.clip(u, eps, 1.0 - eps) - 1.0)


class HaltonSplineSampler:
    """Halton knots, Gaussianised, smoothed by one spline basis; a fixed pool cycled per call."""

    def __init__(self, samples: int, horizon: int, action_dim: int, seed: int = 0, knot_scale: int = 2,
                 degree: int = 3, pool_blocks: int = 16, scramble: bool = True) -> None:
        if min(samples, horizon, action_dim, knot_scale, pool_blocks) < 1 or degree < 0:
            raise ValueError("HaltonSplineSampler: samples, horizon, action_dim, knot_scale, pool_blocks "
                             "must be >= 1 and degree >= 0")
        self.samples, self.horizon, self.action_dim = samples, horizon, action_dim
        self.n_knots = max(1, horizon // knot_scale)
        self.basis = spline_basis(horizon, self.n_knots, degree)
        knots = gaussian_halton(pool_blocks * samples, self.n_knots * action_dim, seed, scramble)
        knots = knots.reshape(pool_blocks, samples, self.n_knots, action_dim)
        # (P, K, n_knots, U) -> (P, K, T, U): the whole smoothing is this one product.
        self.pool = np.einsum("tn,pknu->pktu", self.basis, knots)
        self._next = 0

    def sample(self) -> np.ndarray:
        block = self.pool[self._next % len(self.pool)].copy()
        self._next += 1
        return block

    def reset(self) -> None:
        self._next = 0


class GaussianSampler:
    """White Gaussian noise, independent at every step (mppi_torch's "random" mode)."""

    def __init__(self, samples: int, horizon: int, action_dim: int, seed: int = 0) -> None:
        self.samples, self.horizon, self.action_dim = samples, horizon, action_dim
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        return self._rng.standard_normal((self.samples, self.horizon, self.action_dim))

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)


def make_sampler(method: str, samples: int, horizon: int, action_dim: int, seed: int = 0, knot_scale: int = 2,
                 degree: int = 3, pool_blocks: int = 16) -> NoiseSampler:
    """The sampler named by ``method`` (one of ``SAMPLING_METHODS``)."""
    if method == "halton-spline":
        return HaltonSplineSampler(samples, horizon, action_dim, seed, knot_scale, degree, pool_blocks)
    if method == "gaussian":
        return GaussianSampler(samples, horizon, action_dim, seed)
    raise ValueError(f"unknown sampling method {method!r} (allowed: {', '.join(SAMPLING_METHODS)})")
