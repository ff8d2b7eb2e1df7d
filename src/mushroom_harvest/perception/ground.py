"""The casing as a local surface from the fused cloud, where a bed's casing is not a plane.

A rough casing (furrows and clumps of +-1-2 cm, ``docs/beds.md``) puts part of its own surface
more than ``min_height_m`` above any one plane and part of its caps' tops less: heights must be
measured from the casing *under* each point. ``fit_local_casing`` finds that surface:

1. Lower envelope: a map of ``CELL_M`` cells holding the lowest height above the RANSAC plane of
   the points in each (the casing is the lowest surface a camera above sees in a column).
2. Ground test, the slope filter of airborne laser scanning (Vosselman 2000, "Slope based
   filtering of laser altimetry data", IAPRS 33(B3)): a cell is not ground when some cell within
   ``reach`` lies lower by more than ``slope * distance + TOLERANCE_M``. The casing's own slopes
   stay under ``casing_slope`` (0.5-0.8 on generated beds), so every cell of a casing lump passes;
   a cap's rim is a vertical step, a partly sunk cap's dome meets the casing at a slope above 2,
   so the cells of its edge fail. The test is a grey erosion with a cone-shaped structuring
   element. Regions wholly enclosed by cells that failed (the top of a partly sunk cap, ringed by
   its steep edge) are not ground either (``binary_fill_holes``).
3. Colour, where the cloud has it: points whose brightness marks them as caps or stems against
   the bed's own casing colours (``colour.cap_likeness``) are never ground.
4. Surface: the per-cell medians of the ground points on a grid of ``casing_cell_m``, cells
   without ground (under caps) filled from around them (``bedframe._grid_surface``: grown in,
   relaxed to a membrane, lightly smoothed), after which points more than ``TOLERANCE_M`` off
   that surface (a stem's foot, a rim) drop out of the ground and it is fitted once more.
5. Flat or not: when the surface stays within ``flat_casing_m`` of the plane (its 1st to 99th
   percentile over the ground), the casing *is* the plane and the plane is returned, so a flat
   bed is measured exactly as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import EstimateConfig
from .bedframe import CasingSurface, _grid_surface
from .colour import cap_like
from .estimate import Plane

CELL_M = 0.002          # lower-envelope cell: above the 1.5 mm voxel, so most cells hold a point (m)
TOLERANCE_M = 0.0025    # allowance of the ground test: noise, and a cell's min vs its centre on a slope (m)
REACH_MARGIN_M = 0.005  # the ground test looks this far beyond the largest cap's radius (m)


@dataclass(frozen=True)
class LocalCasing:
    """A casing that is not a plane: ``surface`` is its height above ``plane`` on a grid over world
    xy. ``height`` is the ``Casing`` protocol of ``estimate``: the height of points above the
    casing under them (along the plane's normal; the plane is the bed's, near level)."""

    plane: Plane
    surface: CasingSurface
    span_m: tuple[float, float] = (0.0, 0.0)   # 1st and 99th percentile of the surface over its ground

    def height(self, points: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points)
        return self.plane.height(points) - self.surface.surface(points[:, :2])

    def height_above_lowest(self, point: np.ndarray, radius_m: float) -> float:
        """Height of ``point`` above the lowest the casing lies within ``radius_m`` of it (in
        plan): how far a partly sunk cap's rim stands above the casing on its low side."""
        r = np.linspace(0.0, radius_m, 6)[:, None]
        phi = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)[None, :]
        xy = np.column_stack([(point[0] + r * np.cos(phi)).ravel(), (point[1] + r * np.sin(phi)).ravel()])
        return float(self.plane.height(np.asarray(point, dtype=float)[None])[0] - self.surface.surface(xy).min())

    def world_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """World height of the casing at world ``(x, y)``: the point over ``(x, y)`` whose height
        above the plane is the surface's, ``n . p + offset = s`` solved for z."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        shape = np.broadcast_shapes(x.shape, y.shape)
        x, y = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
        s = self.surface.surface(np.column_stack([x, y]))
        n = self.plane.normal
        return ((s - self.plane.offset - n[0] * x - n[1] * y) / n[2]).reshape(shape)


def cell_index(xy: np.ndarray, cell_m: float) -> tuple[np.ndarray, tuple[int, int], np.ndarray]:
    """The grid of ``cell_m`` cells round ``xy`` (a cell's margin each side): its lower corner, its
    shape, and each point's cell as a row-major flat index."""
    lo = xy.min(axis=0) - cell_m
    shape = tuple(int(v) for v in np.floor((xy.max(axis=0) - lo) / cell_m).astype(int) + 2)
    ij = np.floor((xy - lo) / cell_m).astype(int)
    return lo, (shape[0], shape[1]), ij[:, 0] * shape[1] + ij[:, 1]


def lower_envelope(cell: np.ndarray, h: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Lowest ``h`` of the points in each cell (``cell``: their flat indices), NaN where empty."""
    low = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(low, cell, h)
    low[~np.isfinite(low)] = np.nan
    return low.reshape(shape)


def slope_test(low: np.ndarray, cell_m: float, slope: float, reach_m: float, tolerance_m: float) -> np.ndarray:
    """Cells of the lower envelope ``low`` (NaN: empty) that are ground: no cell within ``reach_m``
    lies lower than ``slope * distance + tolerance_m`` below them (Vosselman 2000), and none is
    enclosed by cells that fail. Empty cells are not ground."""
    r = max(1, math.ceil(reach_m / cell_m))
    d = np.hypot(*np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")) * cell_m
    footprint = d <= reach_m
    # grey_erosion(structure=s) is min over the footprint of (input - s): s = -slope * d makes it
    # the cone envelope min_q (z_q + slope |p - q|).
    z = np.where(np.isfinite(low), low, np.inf)
    cone = ndimage.grey_erosion(z, footprint=footprint, structure=np.where(footprint, -slope * d, 0.0),
                                mode="constant", cval=np.inf)
    seen = np.isfinite(low)
    fails = seen & (z - cone > tolerance_m)
    fails = ndimage.binary_fill_holes(fails) & seen
    return seen & ~fails


def fit_local_casing(points: np.ndarray, plane: Plane, cfg: EstimateConfig,
                     cap_like: np.ndarray | None = None) -> Plane | LocalCasing:
    """The casing under a fused cloud (world frame, z up): ``plane`` where the casing is flat
    (within ``cfg.flat_casing_m``) or ``cfg.casing_cell_m`` is 0, else a ``LocalCasing`` (module
    docstring). ``cap_like``: per point, whether its colour marks it as a cap (never ground)."""
    if cfg.casing_cell_m <= 0 or len(points) < 100:
        return plane
    h = plane.height(points)
    xy = points[:, :2]
    _, shape, cell = cell_index(xy, CELL_M)
    # a cap-coloured point's column is no casing: the envelope is of the others
    casing = np.ones(len(h), dtype=bool) if cap_like is None else ~cap_like
    if casing.sum() < 100:
        return plane
    low = lower_envelope(cell[casing], h[casing], shape)
    reach = 0.5 * cfg.max_cap_diameter_m + REACH_MARGIN_M
    ground_cell = slope_test(low, CELL_M, cfg.casing_slope, reach, TOLERANCE_M).ravel()
    low_flat = low.ravel()
    ground = casing & ground_cell[cell] & (h - low_flat[cell] < TOLERANCE_M)
    if ground.sum() < 100:
        return plane
    pts = np.column_stack([xy, h])
    cell_m = cfg.casing_cell_m
    g_lo = xy.min(axis=0)
    shape = tuple(int(v) for v in np.ceil((xy.max(axis=0) - g_lo) / cell_m).clip(1))
    surf = CasingSurface(_grid_surface(pts[ground], g_lo, shape, cell_m), g_lo, cell_m)
    # Once more without the ground points that stand above the first surface (a stem's foot, a rim).
    again = ground & (np.abs(h - surf.surface(xy)) < TOLERANCE_M)
    if again.sum() >= 100:
        surf = CasingSurface(_grid_surface(pts[again], g_lo, shape, cell_m), g_lo, cell_m)
        ground = again
    s = surf.surface(xy[ground])
    p1, p99 = np.percentile(s, [1.0, 99.0])
    if max(abs(p1), abs(p99)) <= cfg.flat_casing_m:
        return plane
    return LocalCasing(plane, surf, (float(p1), float(p99)))


def casing_and_colours(points: np.ndarray, colors: np.ndarray | None, plane: Plane, cfg: EstimateConfig
                       ) -> tuple[Plane | LocalCasing, np.ndarray | None]:
    """The casing heights are measured from, and (with colours) which points are cap-like: the
    local surface from geometry alone; the casing's colours from the points on it (within
    ``TOLERANCE_M``); on a rough casing the surface once more with the cap-coloured points kept
    out of its ground (a sunk cap's dome is never casing, whatever its slopes)."""
    ground = fit_local_casing(points, plane, cfg)
    if colors is None:
        return ground, None
    like = cap_like(colors, np.abs(ground.height(points)) < TOLERANCE_M)
    if like is not None and isinstance(ground, LocalCasing):
        ground = fit_local_casing(points, plane, cfg, like)
    return ground, like

