"""The casing surface of a bed, free of any physics engine: flat, or rough with furrows and clumps.

A bed's casing is ``z = casing_height + relief(x, y)`` (world frame, z up, metres). A flat casing
has no relief. A rough one (``kind: rough``) is a seeded smooth random field:

Furrows
    ``f(x, y) = A sum_i w_i cos(k_i (x cos t_i + y sin t_i) + p_i)``, ``N_WAVES`` plane waves
    (a random-phase sum of sinusoids, the classic construction of a smooth Gaussian-like random
    surface: Rice 1944, "Mathematical analysis of random noise", sec. 3.7) with directions
    ``t_i ~ U(0, pi)``, wavelengths ``2 pi / k_i = wavelength_m * U(0.7, 1.4)``, phases
    ``p_i ~ U(0, 2 pi)`` and weights ``w_i ~ U(0.5, 1)`` normalised to sum 1, so ``|f| <= A``
    (``A = amplitude_m``) everywhere.
Clumps
    ``clumps`` Gaussian lumps ``h_k exp(-r^2 / (2 s^2))`` centred uniformly over the bed, heights
    ``h_k = A * U(0.5, 1)``, ``s = clump_size_m / (2 sqrt(2 ln 2))`` (``clump_size_m`` is the
    lump's full width at half its height).
Mean
    The lumps' mean over the bed, ``sum_k h_k 2 pi s^2 / (size_x size_y)`` (the integral of a
    2-D Gaussian), is subtracted, so ``casing_height`` is the casing's mean level (exactly so for
    lumps well inside the bed) and the relief lies in ``relief_bounds``.

The field is defined everywhere; the engines model it on the bed plus ``CASING_MARGIN_M`` each
side (the area the flat casing's box covers) from the samples of ``BedSurface.grid``, which
both PyBullet and MuJoCo read, so they see the same heights. The default grid spacing keeps the
piecewise-linear engines within ``GRID_TOLERANCE_M`` of ``height_at``.

``kind: grid`` is a *measured* casing: relief samples on a square grid centred on the bed (what
perception saw of a rough casing, ``PerceptionResult.perceived_bed``), read bilinearly. Its grid
is the engines' grid as it stands, so PyBullet and MuJoCo model exactly the measured samples.

``Casing`` is what a bed file holds (its ``bed.casing`` mapping); ``BedSurface`` (``Bed.surface``)
adds the bed's size and height and answers heights, normals and grids.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import ConfigError, check_value

CASING_KINDS = ("flat", "rough", "grid")
CASING_MARGIN_M = 0.05          # the modelled casing reaches this far beyond the bed on each side
N_WAVES = 6
WAVELENGTH_SPREAD = (0.7, 1.4)  # each wave's wavelength / wavelength_m
WAVE_WEIGHT = (0.5, 1.0)
CLUMP_HEIGHT_RATIO = (0.5, 1.0)  # clump height / amplitude_m
GRID_TOLERANCE_M = 5e-4         # the default grid's bound on |piecewise-linear - height_at|
GRID_SPACING_M = (0.001, 0.01)  # the default grid spacing is clipped to this
MAX_GRID_POINTS = 1 << 20       # beyond this the grid gets coarser than the tolerance asks
MAX_RELIEF_M = 0.2              # a grid casing's samples lie within +-this of casing_height
_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
_STREAM = 0xCA5  # mixed into the casing's seed: a generator seeded with the same number draws other numbers

#: key: (type, low, high, low open); the rough casing's keys and their ranges
_RANGES: dict[str, tuple[type, float, float, bool]] = {
    "amplitude_m": (float, 0.0, 0.1, True),
    "wavelength_m": (float, 0.01, 5.0, False),
    "clumps": (int, 0, 1000, False),
    "clump_size_m": (float, 0.0, 1.0, True),
    "seed": (int, 0, 2**63 - 1, False),
}


class ReliefSamples:
    """A measured casing's relief (m, above ``casing_height``) on a square grid of ``spacing_m``
    centred on the bed: ``relief[j, i]`` at ``x = (i - (nx - 1) / 2) spacing``,
    ``y = (j - (ny - 1) / 2) spacing``. Compared and hashed by value (a ``Casing`` is a cache key)."""

    def __init__(self, spacing_m: float, relief: np.ndarray) -> None:
        z = np.array(relief, dtype=float)
        z.setflags(write=False)
        self.spacing_m, self.relief = float(spacing_m), z
        self._key = (self.spacing_m, z.shape, z.tobytes())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ReliefSamples) and self._key == other._key

    def __hash__(self) -> int:
        return hash(self._key)

    def __repr__(self) -> str:
        return f"ReliefSamples(spacing_m={self.spacing_m}, shape={self.relief.shape})"

    @property
    def half_extent_m(self) -> tuple[float, float]:
        ny, nx = self.relief.shape
        return 0.5 * (nx - 1) * self.spacing_m, 0.5 * (ny - 1) * self.spacing_m

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.relief.shape
        return ((np.arange(nx) - 0.5 * (nx - 1)) * self.spacing_m, (np.arange(ny) - 0.5 * (ny - 1)) * self.spacing_m)

    def _cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ny, nx = self.relief.shape
        hx, hy = self.half_extent_m
        u = np.clip((x + hx) / self.spacing_m, 0.0, nx - 1.000001)
        v = np.clip((y + hy) / self.spacing_m, 0.0, ny - 1.000001)
        i, j = np.floor(u).astype(int), np.floor(v).astype(int)
        return i, j, u - i, v - j

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear reading (clamped to the edge outside the grid)."""
        i, j, fu, fv = self._cell(x, y)
        z = self.relief
        return ((1 - fu) * (1 - fv) * z[j, i] + fu * (1 - fv) * z[j, i + 1]
                + (1 - fu) * fv * z[j + 1, i] + fu * fv * z[j + 1, i + 1])

    def gradient(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``(dz/dx, dz/dy)`` of the bilinear reading, (..., 2) (0 across the clamped edge)."""
        i, j, fu, fv = self._cell(x, y)
        z, h = self.relief, self.spacing_m
        gx = ((1 - fv) * (z[j, i + 1] - z[j, i]) + fv * (z[j + 1, i + 1] - z[j + 1, i])) / h
        gy = ((1 - fu) * (z[j + 1, i] - z[j, i]) + fu * (z[j + 1, i + 1] - z[j, i + 1])) / h
        hx, hy = self.half_extent_m
        gx = np.where(np.abs(x) > hx, 0.0, gx)
        gy = np.where(np.abs(y) > hy, 0.0, gy)
        return np.stack([gx, gy], axis=-1)


@dataclass(frozen=True)
class Casing:
    """The casing's shape parameters as a bed file holds them (``bed.casing``); metres.

    ``kind`` "flat" (the default: the plane ``z = casing_height``; the other fields unused),
    "rough": furrows of amplitude ``amplitude_m`` and nominal wavelength ``wavelength_m``, plus
    ``clumps`` lumps of width ``clump_size_m`` (module docstring), all drawn from ``seed``; or
    "grid": measured relief ``samples`` (``ReliefSamples``; the other fields unused)."""

    kind: str = "flat"
    amplitude_m: float = 0.01
    wavelength_m: float = 0.08
    clumps: int = 6
    clump_size_m: float = 0.03
    seed: int = 0
    samples: ReliefSamples | None = None

    @property
    def is_flat(self) -> bool:
        return self.kind == "flat"

    def to_dict(self) -> dict[str, Any]:
        if self.is_flat:
            return {"kind": "flat"}
        if self.kind == "grid":
            assert self.samples is not None
            return {"kind": "grid", "spacing_m": self.samples.spacing_m,
                    "relief_m": [[float(v) for v in row] for row in self.samples.relief]}
        return {"kind": self.kind, "amplitude_m": self.amplitude_m, "wavelength_m": self.wavelength_m,
                "clumps": self.clumps, "clump_size_m": self.clump_size_m, "seed": self.seed}


def grid_casing(spacing_m: float, relief: np.ndarray) -> Casing:
    """A measured casing from relief samples (m above ``casing_height``) centred on the bed, kept
    to 1 um (what a bed file writes, so that it reads back the same)."""
    return Casing(kind="grid", samples=ReliefSamples(spacing_m, np.round(np.asarray(relief, dtype=float), 6)))


FLAT = Casing()


def parse_casing(data: Any, where: str) -> Casing:
    """A ``bed.casing`` mapping as a Casing; one ConfigError line naming key, value and range."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} = {data!r}: expected a mapping such as {{kind: flat}} or {{kind: rough, ...}}")
    kind = data.get("kind", "flat")
    if kind not in CASING_KINDS:
        raise ConfigError(f"{where}.kind = {kind!r}: must be one of {', '.join(CASING_KINDS)}")
    allowed = {"flat": ("kind",), "rough": ("kind", *_RANGES), "grid": ("kind", "spacing_m", "relief_m")}[kind]
    for key in data:
        if key not in allowed:
            raise ConfigError(f"{where}.{key}: unknown key for a {kind} casing (allowed: {', '.join(allowed)})")
    if kind == "flat":
        return FLAT
    if kind == "grid":
        return _parse_grid(data, where)
    values: dict[str, Any] = {}
    for key, (typ, lo, hi, lo_open) in _RANGES.items():
        if key in data:
            values[key] = check_value(f"{where}.{key}", data[key], typ, {"lo": lo, "hi": hi, "lo_open": lo_open})
    return Casing(kind="rough", **values)


def _parse_grid(data: dict[str, Any], where: str) -> Casing:
    """A ``kind: grid`` mapping: ``spacing_m`` and ``relief_m``, rows along y of values along x."""
    for key in ("spacing_m", "relief_m"):
        if key not in data:
            raise ConfigError(f"{where}: missing '{key}' for a grid casing")
    spacing = check_value(f"{where}.spacing_m", data["spacing_m"], float, {"lo": 0.0, "hi": 1.0, "lo_open": True})
    rows = data["relief_m"]
    try:
        z = np.array(rows, dtype=float)
    except (TypeError, ValueError):
        z = None
    if z is None or z.ndim != 2 or min(z.shape) < 2:
        raise ConfigError(f"{where}.relief_m: expected rows of numbers, at least 2 x 2, all rows as long")
    if not np.all(np.isfinite(z)) or np.abs(z).max() > MAX_RELIEF_M:
        raise ConfigError(f"{where}.relief_m: every value must be finite and within +-{MAX_RELIEF_M} m")
    return grid_casing(spacing, z)


@dataclass(frozen=True)
class _Terms:
    """The drawn relief: plane waves (wave vectors, phases, amplitudes) and clumps."""

    k: np.ndarray        # (N, 2) wave vectors, rad/m
    phase: np.ndarray    # (N,)
    amp: np.ndarray      # (N,) m, summing to amplitude_m
    centre: np.ndarray   # (K, 2) m
    height: np.ndarray   # (K,) m
    sigma: float         # m
    mean: float          # m, the clumps' mean over the bed (subtracted)


@functools.lru_cache(maxsize=64)
def _terms(casing: Casing, size: tuple[float, float]) -> _Terms:
    rng = np.random.default_rng([_STREAM, casing.seed])
    theta = rng.uniform(0.0, math.pi, N_WAVES)
    lam = casing.wavelength_m * rng.uniform(*WAVELENGTH_SPREAD, N_WAVES)
    phase = rng.uniform(0.0, 2.0 * math.pi, N_WAVES)
    w = rng.uniform(*WAVE_WEIGHT, N_WAVES)
    k = (2.0 * math.pi / lam)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    amp = casing.amplitude_m * w / w.sum()
    half = np.asarray(size, dtype=float) / 2.0
    centre = rng.uniform(-1.0, 1.0, (casing.clumps, 2)) * half
    height = casing.amplitude_m * rng.uniform(*CLUMP_HEIGHT_RATIO, casing.clumps)
    sigma = casing.clump_size_m * _FWHM_TO_SIGMA
    mean = float(height.sum() * 2.0 * math.pi * sigma**2 / (size[0] * size[1]))
    return _Terms(k, phase, amp, centre, height, sigma, mean)


@dataclass(frozen=True)
class HeightGrid:
    """Casing heights on a regular grid centred on the bed: ``z[j, i]`` at ``(x[i], y[j])``, world
    metres. Flattened row by row (``z.ravel()``, x fastest) it is PyBullet's ``heightfieldData``
    (``numHeightfieldRows = len(x)``) and MuJoCo's hfield data (``nrow = len(y)``, ``ncol = len(x)``)."""

    x: np.ndarray   # (nx,) ascending
    y: np.ndarray   # (ny,) ascending
    z: np.ndarray   # (ny, nx)

    @property
    def spacing_m(self) -> tuple[float, float]:
        return float(self.x[1] - self.x[0]), float(self.y[1] - self.y[0])

    @property
    def half_extent_m(self) -> tuple[float, float]:
        return float(self.x[-1]), float(self.y[-1])

    @property
    def z_range(self) -> tuple[float, float]:
        return float(self.z.min()), float(self.z.max())

    def interpolate(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Bilinear reading of the grid (inside it; points outside are clamped to the edge)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        (dx, dy), nx, ny = self.spacing_m, len(self.x), len(self.y)
        u = np.clip((x - self.x[0]) / dx, 0.0, nx - 1.000001)
        v = np.clip((y - self.y[0]) / dy, 0.0, ny - 1.000001)
        i, j = np.floor(u).astype(int), np.floor(v).astype(int)
        fu, fv = u - i, v - j
        z = self.z
        return ((1 - fu) * (1 - fv) * z[j, i] + fu * (1 - fv) * z[j, i + 1]
                + (1 - fu) * fv * z[j + 1, i] + fu * fv * z[j + 1, i + 1])


@dataclass(frozen=True)
class BedSurface:
    """A bed's casing surface: ``z = base_z + relief(x, y)``, vectorised over numpy arrays (the
    ground truth; ``perception.bedframe.CasingSurface`` is a casing measured from points)."""

    casing: Casing
    size: tuple[float, float]
    base_z: float

    @property
    def is_flat(self) -> bool:
        return self.casing.is_flat

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """Half sides of the modelled casing: the bed plus CASING_MARGIN_M each side (a grid
        casing: its samples' extent)."""
        if self.casing.kind == "grid" and self.casing.samples is not None:
            return self.casing.samples.half_extent_m
        return self.size[0] / 2.0 + CASING_MARGIN_M, self.size[1] / 2.0 + CASING_MARGIN_M

    @property
    def is_grid(self) -> bool:
        return self.casing.kind == "grid"

    def relief_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Height above ``base_z`` (m) at world ``(x, y)``; arrays broadcast."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        if self.is_flat:
            return np.zeros(np.broadcast_shapes(x.shape, y.shape))
        if self.is_grid:
            x, y = np.broadcast_arrays(x, y)
            return self._samples.value(x, y)
        t = _terms(self.casing, self.size)
        arg = x[..., None] * t.k[:, 0] + y[..., None] * t.k[:, 1] + t.phase
        out = (t.amp * np.cos(arg)).sum(axis=-1)
        if len(t.height):
            r2 = (x[..., None] - t.centre[:, 0]) ** 2 + (y[..., None] - t.centre[:, 1]) ** 2
            out = out + (t.height * np.exp(-r2 / (2.0 * t.sigma**2))).sum(axis=-1)
        return out - t.mean

    def height_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """World height (m) of the casing surface at ``(x, y)``."""
        return self.base_z + self.relief_at(x, y)

    def height(self, points: np.ndarray) -> np.ndarray:
        """Height of world points (N, 3) above the casing below them, vertically (m): the
        ``Casing`` protocol of ``perception.estimate`` (as its ``Plane`` and ``bedframe``'s surface)."""
        p = np.asarray(points, dtype=float)
        return p[..., 2] - self.height_at(p[..., 0], p[..., 1])

    def gradient_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """``(dz/dx, dz/dy)`` of the surface, (..., 2), the analytic derivative of the relief."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        shape = np.broadcast_shapes(x.shape, y.shape)
        if self.is_flat:
            return np.zeros((*shape, 2))
        if self.is_grid:
            x, y = np.broadcast_arrays(x, y)
            return self._samples.gradient(x, y)
        t = _terms(self.casing, self.size)
        arg = x[..., None] * t.k[:, 0] + y[..., None] * t.k[:, 1] + t.phase
        s = -t.amp * np.sin(arg)
        g = np.stack([(s * t.k[:, 0]).sum(axis=-1), (s * t.k[:, 1]).sum(axis=-1)], axis=-1)
        if len(t.height):
            dx, dy = x[..., None] - t.centre[:, 0], y[..., None] - t.centre[:, 1]
            bump = t.height * np.exp(-(dx**2 + dy**2) / (2.0 * t.sigma**2)) / t.sigma**2
            g = g - np.stack([(bump * dx).sum(axis=-1), (bump * dy).sum(axis=-1)], axis=-1)
        return np.broadcast_to(g, (*shape, 2)).copy()

    def normal_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Unit upward normal ``(-dz/dx, -dz/dy, 1) / norm``, (..., 3)."""
        g = self.gradient_at(x, y)
        n = np.concatenate([-g, np.ones((*g.shape[:-1], 1))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def relief_bounds(self) -> tuple[float, float]:
        """Bounds on the relief (m): the furrows' ``+-A`` plus every clump stacked, less their mean."""
        if self.is_flat:
            return 0.0, 0.0
        if self.is_grid:
            return float(self._samples.relief.min()), float(self._samples.relief.max())
        t = _terms(self.casing, self.size)
        return -self.casing.amplitude_m - t.mean, self.casing.amplitude_m + float(t.height.sum()) - t.mean

    def default_spacing_m(self) -> float:
        """The grid spacing whose piecewise-linear surface stays within GRID_TOLERANCE_M of the field:
        linear interpolation across a cell diagonal of length ``sqrt(2) h`` errs by at most
        ``M (sqrt(2) h)^2 / 8 = M h^2 / 4`` for curvature ``|z''| <= M`` (the interpolation error
        bound ``M L^2 / 8``, e.g. Burden & Faires, Numerical Analysis, Thm 3.3), with
        ``M = sum_i a_i k_i^2 + max_k h_k / s^2`` (the waves' and a clump's peak curvature)."""
        if self.is_flat:
            return GRID_SPACING_M[1]
        if self.is_grid:
            return self._samples.spacing_m
        t = _terms(self.casing, self.size)
        curv = float((t.amp * (t.k**2).sum(axis=1)).sum())
        if len(t.height):
            curv += float(t.height.max()) / t.sigma**2
        return float(np.clip(math.sqrt(4.0 * GRID_TOLERANCE_M / curv), *GRID_SPACING_M))

    def grid(self, resolution_m: float | None = None) -> HeightGrid:
        """Samples of the surface over the modelled area at spacing <= ``resolution_m`` (default
        ``default_spacing_m``), the heights the engines use. Cached; the arrays are read-only."""
        if self.is_grid and resolution_m is None:
            return _sample_grid(self)
        res = self.default_spacing_m() if resolution_m is None else float(resolution_m)
        if not res > 0:
            raise ConfigError(f"casing grid resolution = {resolution_m!r}: must be > 0 (m)")
        return _grid(self, res)

    @property
    def _samples(self) -> ReliefSamples:
        assert self.casing.samples is not None, "a grid casing holds its samples"
        return self.casing.samples


@functools.lru_cache(maxsize=16)
def _sample_grid(surface: BedSurface) -> HeightGrid:
    """A grid casing's own samples as the engines' grid: the measured heights, nothing resampled."""
    s = surface.casing.samples
    assert s is not None
    x, y = s.axes()
    z = surface.base_z + s.relief
    for a in (x, y, z):
        a.setflags(write=False)
    return HeightGrid(x, y, z)


@functools.lru_cache(maxsize=16)
def _grid(surface: BedSurface, res: float) -> HeightGrid:
    hx, hy = surface.half_extent_m
    while True:
        nx, ny = (math.ceil(2.0 * h / res) + 1 for h in (hx, hy))
        if nx * ny <= MAX_GRID_POINTS:
            break
        res *= 1.25
    x, y = np.linspace(-hx, hx, nx), np.linspace(-hy, hy, ny)
    z = surface.height_at(x[None, :], y[:, None])
    for a in (x, y, z):
        a.setflags(write=False)
    return HeightGrid(x, y, z)
