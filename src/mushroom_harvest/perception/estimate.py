"""Mushroom pose estimation on the fused point cloud, after Retsinas et al. 2023 and Mavridis et al.

No learned model: geometry does it.

1. Casing plane: RANSAC (Open3D ``segment_plane``), refined by least squares on its inliers;
   points lower than ``min_height_m`` above it are dropped (casing, the visible foot of stems).
   Where the casing is not a plane, heights are measured from the local casing surface instead
   (``ground.py``; the map of step 2 then holds heights above the plane, which it does not tilt).
2. Instances: a top-down height map of what is left, smoothed; every cap top is a local maximum
   (at least ``peak_radius_m`` from a higher one); a marker watershed by immersion on the height
   map grows one region per top, so touching caps split along the
   valley between their domes; a region whose top rises less than ``peak_prominence_m`` above the
   lowest point on the line to an adjacent region's top is merged into it (noise bumps on one cap).
   A small cap beside a taller one, whose rim is nearer its top than ``peak_radius_m``, gets a top
   of its own where a step (``CLIFF_M``) cuts its dome off, and tops across such a step are never
   merged.
3. Per cap: a robust least-squares fit of the project's cap shape (``mushroom/geometry.py``: a
   spherical dome on a vertical margin band) to the region's points, parameters apex (3), axis tilt
   (2), cap radius and height ratio, started from a sphere through the points round the region's
   top. A sphere has no axis of its own, so the axis comes from where the dome ends and the band
   begins: the rim circle's centre relative to the sphere's, and the band's direction; a weak
   prior on the tilt holds caps whose band is unseen. Points of a cluster are then reassigned to
   the cap whose surface they lie on and the caps refitted, so that a neighbour's margin does not
   drag a fit. Points well under the height map's top surface inside a cap's disc are left out
   (a stem seen from the side: the model is the cap's outer surface), the radius is bounded by the
   region's plan area and by the farthest of the cap's points from its axis (a flat, open cap's
   dome could otherwise grow along its sphere past the rim), and a fit that ends at the deepest
   cap shape allowed is retried from a narrower, upright start (its margin had grown down onto
   what lies under a too-wide rim).
4. Confidence: the share of the region's points on the fitted surface times a plausibility factor
   of the fitted shape (diameter, height ratio, rim above the casing, enough points, its disc seen
   from above covered by data). With colours (``colour.py``), a fit whose points are mostly not
   cap-coloured is casing and dropped; on a local casing, cap-coloured points down to
   ``LOW_CAP_M`` join the refits and vouch for a rim hidden in the casing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.optimize import least_squares

from ..mushroom.geometry import MARGIN_FRACTION
from . import EstimateConfig

# Fixed rules of the fits (the tunable ones are EstimateConfig's); each with its reason.
INLIER_M = 0.0015          # a point within this of the fitted surface counts as on it (m)
GATE_M = 0.004             # points farther than this from a fit are not used in the next round (m)
BELOW_RIM_M = 0.002        # points lower than this under the cap's underside are not the cap's (m)
FLOOD_STEP_M = 0.0005    # water-level step of the watershed (m)
MAX_TILT = math.tan(math.radians(30.0))        # bound of the fitted tilt parameters
HEIGHT_RATIO = (0.15, 0.6)                     # cap height / cap diameter (0.6: scene.py's limit)
TOP_PATCH_M = 0.006        # the apex height starts at the points this near (xy) the region's top
TYPICAL_HEIGHT_RATIO = 0.43  # cap height / diameter the fit starts from (harvest-size caps: 0.38-0.48)
CONTESTED_CELLS = 2   # cells either side of a boundary between two regions
UNDER_TOP_M = 0.0025  # a point this far under its height-map cell's top is hidden under a surface (m)
INTERIOR = 0.7        # share of the starting cap radius inside which hidden points are a stem
RADIUS_SLACK = 1.2    # a fitted cap radius is at most this times the radius of its region's plan area
RETRY_SHRINK = 0.9    # a fit pinned at the deepest cap is retried from this share of its radius
RATIO_EDGE = 0.02     # a height ratio this near its bound scores less, down to 0 at the bound
RIM_SLACK_M = 0.001   # and at most this beyond the 99th percentile of its points' distance from its axis (m)
CLIFF_M = 0.005       # a step this high between neighbouring height-map cells is a cap's edge; a dome's
                      # own slope near its rim rises 2-4 mm per 1 mm cell (m)
TOP_CELLS = 3         # a shadowed top is the highest cell within this many cells
CAP_COLOUR_SHARE = 0.5  # a fit needs more than this share of its points cap-coloured, where there are colours
LOW_CAP_M = 0.004     # on a rough casing, cap-coloured points this high above it are foreground (m)
COVER_CELL_M = 0.003  # cells of the coverage test: two voxels of the fused cloud, so a seen surface fills each (m)
COVER_RADIUS = 0.9    # the coverage test looks at this share of a fitted cap's radius (its rim may hide)
COVER = (0.6, 0.8)    # a fit whose disc the data cover this little scores 0, this much or more in full
RIM_FULL_M = 0.01     # a cap's rim this high above the casing is fully plausible (m)
SINK_RING_M = 0.015   # a sunk cap's rim is judged against the casing this far beyond it (scene.SINK_RING_M)


@dataclass(frozen=True)
class Detection:
    """One mushroom as perception sees it (world frame, metres). ``ready``: its cap is big enough
    to pick (``harvest.min_cap_diameter_m``, set by ``mark_ready``); a pin or button is not."""

    apex: np.ndarray          # (3,) top of the cap on its axis
    axis: np.ndarray          # (3,) unit stem axis, pointing up
    cap_diameter: float
    cap_height: float
    score: float              # confidence in [0, 1]
    n_points: int
    ready: bool = False

    def to_dict(self) -> dict[str, object]:
        return {"apex": [round(float(v), 6) for v in self.apex], "axis": [round(float(v), 6) for v in self.axis],
                "cap_diameter": round(float(self.cap_diameter), 6), "cap_height": round(float(self.cap_height), 6),
                "score": round(float(self.score), 4), "ready": bool(self.ready)}


def mark_ready(detections: list[Detection], min_cap_diameter_m: float) -> list[Detection]:
    """The detections with ``ready`` set: cap diameter at least ``min_cap_diameter_m`` (the
    grower's rule, ``harvest.min_cap_diameter_m``)."""
    return [replace(d, ready=bool(d.cap_diameter >= min_cap_diameter_m)) for d in detections]


@dataclass(frozen=True)
class Plane:
    """``normal . p + offset = 0``, unit normal pointing up (away from the casing)."""

    normal: np.ndarray
    offset: float

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


# ----------------------------------------------------------------------------- casing plane

def fit_casing_plane(points: np.ndarray, threshold_m: float, seed: int = 0) -> tuple[Plane, np.ndarray]:
    """The dominant plane (RANSAC) refined by least squares on its inliers, and the inlier mask."""
    o3d.utility.random.seed(seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, idx = pc.segment_plane(distance_threshold=threshold_m, ransac_n=3, num_iterations=300)
    inliers = np.zeros(len(points), dtype=bool)
    inliers[np.asarray(idx, dtype=int)] = True
    centre = points[inliers].mean(axis=0)
    _, _, vt = np.linalg.svd(points[inliers] - centre, full_matrices=False)
    normal = vt[2] if vt[2][2] > 0 else -vt[2]
    return Plane(normal, -float(normal @ centre)), inliers


# ----------------------------------------------------------------------------- instances

@dataclass(frozen=True)
class HeightMap:
    """Top-down map of the highest point per cell, heights above the casing plane (m)."""

    height: np.ndarray         # (ny, nx), NaN where empty
    origin: np.ndarray         # (2,) world xy of cell (0, 0)'s corner
    cell_m: float

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy - self.origin) / self.cell_m).astype(int)
        ny, nx = self.height.shape
        return np.clip(ij[:, 1], 0, ny - 1), np.clip(ij[:, 0], 0, nx - 1)


def height_map(xy: np.ndarray, h: np.ndarray, cell_m: float) -> HeightMap:
    """Max height per cell; empty cells filled from their neighbours (two passes of a 3x3 max)."""
    lo = xy.min(axis=0) - 2 * cell_m
    n = np.ceil((xy.max(axis=0) + 2 * cell_m - lo) / cell_m).astype(int)
    grid = np.full((n[1], n[0]), -np.inf)
    ij = np.floor((xy - lo) / cell_m).astype(int)
    order = np.argsort(h)
    grid[ij[order, 1], ij[order, 0]] = h[order]
    for _ in range(2):
        filled = ndimage.maximum_filter(grid, size=3)
        grid = np.where(np.isfinite(grid), grid, filled)
    return HeightMap(np.where(np.isfinite(grid), grid, np.nan), lo, cell_m)


def _disk(radius_cells: int) -> np.ndarray:
    r = np.arange(-radius_cells, radius_cells + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius_cells**2


def split_instances(hmap: HeightMap, cfg: EstimateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Label image (0 = background, 1..K = caps) from a marker watershed on the height map, and
    the world xy of each region's top, (K, 2)."""
    h = np.nan_to_num(hmap.height, nan=0.0)
    occupied = h > cfg.min_height_m
    smooth = ndimage.gaussian_filter(h, sigma=1.5e-3 / hmap.cell_m)
    radius = max(1, round(cfg.peak_radius_m / hmap.cell_m))
    peaks = (smooth == ndimage.maximum_filter(smooth, footprint=_disk(radius))) & occupied
    patches = surface_patches(h, occupied, CLIFF_M)
    peaks |= _shadowed_tops(smooth, patches, peaks, radius)
    markers, k = ndimage.label(peaks)
    if k == 0:
        return np.zeros(h.shape, dtype=np.int32), np.zeros((0, 2))
    labels = _flood(smooth, markers.astype(np.int32), occupied, FLOOD_STEP_M)
    tops = np.asarray(ndimage.center_of_mass(peaks, markers, index=np.arange(1, k + 1))).reshape(-1, 2)
    labels, tops = _merge_low_saddles(labels, tops, smooth, h, cfg.peak_prominence_m, patches)
    return labels, hmap.origin + (tops[:, ::-1] + 0.5) * hmap.cell_m


def surface_patches(height: np.ndarray, occupied: np.ndarray, cliff_m: float) -> np.ndarray:
    """Connected pieces of the height map between its cliffs (0: none): cells with a neighbour
    (3 x 3) higher or lower by more than ``cliff_m``, or outside ``occupied``, are left out, and
    the rest labelled 8-connected. A cap's dome is one piece, cut off at its rim by the step
    down to the casing or to a lower neighbour it overhangs."""
    low = ndimage.minimum_filter(height, size=3)
    high = ndimage.maximum_filter(height, size=3)
    smooth_cells = occupied & (high - height <= cliff_m) & (height - low <= cliff_m)
    labels, _ = ndimage.label(smooth_cells, structure=np.ones((3, 3)))
    return labels


def _shadowed_tops(smooth: np.ndarray, patches: np.ndarray, peaks: np.ndarray, radius: int) -> np.ndarray:
    """Tops the ``peak_radius_m`` rule misses: a small cap (a button) beside a taller one has a
    higher cell within the radius, the taller cap's rim, though it is a dome of its own (a piece of
    its own between cliffs, ``surface_patches``). Such a top is the highest cell within the
    radius *of its own piece* and within ``TOP_CELLS`` of any cell at all (which keeps out a
    rim's highest cell, next to its dome's higher ones)."""
    out = np.zeros_like(peaks)
    local = smooth == ndimage.maximum_filter(smooth, size=2 * TOP_CELLS + 1)
    disk = _disk(radius)
    for lab, where in enumerate(ndimage.find_objects(patches), start=1):
        if where is None:
            continue
        box = tuple(slice(max(w.start - radius, 0), w.stop + radius) for w in where)
        mine = patches[box] == lab
        if peaks[box][mine].any():
            continue
        h = np.where(mine, smooth[box], -np.inf)
        top = mine & (h == ndimage.maximum_filter(h, footprint=disk)) & local[box]
        out[box] |= top
    return out


def _flood(height: np.ndarray, markers: np.ndarray, mask: np.ndarray, step_m: float) -> np.ndarray:
    """Marker watershed by immersion: lower the water level from the highest top in ``step_m``
    steps; at each level every region grows (8-connected) into the cells of ``mask`` at or above
    it that touch it, until none is left. A cell so goes to the top it joins by the highest path,
    which is what splits two domes along the valley between them. (``scipy.ndimage.watershed_ift``
    does not do this: it costs a path by the cell it enters, not by its lowest point, and lets a
    low ring of one region wrap round a neighbour's dome.)"""
    labels = np.where(mask, markers, 0)
    ring = np.ones((3, 3), dtype=bool)
    lowest = float(height[mask].min()) if mask.any() else 0.0
    for level in np.arange(float(height.max()), lowest - step_m, -step_m):
        wet = mask & (height >= level)
        while True:
            grown = ndimage.grey_dilation(labels, footprint=ring)
            new = wet & (labels == 0) & (grown > 0)
            if not new.any():
                break
            labels[new] = grown[new]
    return labels


def _adjacent_pairs(labels: np.ndarray) -> set[tuple[int, int]]:
    pairs: set[tuple[int, int]] = set()
    for axis in (0, 1):
        a = np.take(labels, range(labels.shape[axis] - 1), axis=axis)
        b = np.take(labels, range(1, labels.shape[axis]), axis=axis)
        m = (a != b) & (a > 0) & (b > 0)
        pairs |= {(int(min(i, j)), int(max(i, j))) for i, j in zip(a[m], b[m], strict=True)}
    return pairs


def _merge_low_saddles(labels: np.ndarray, tops: np.ndarray, smooth: np.ndarray, raw: np.ndarray,
                       prominence_m: float, patches: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Merge a region into an adjacent one when its top (``tops[i - 1]``, the cell of region i's
    peak) is less than ``prominence_m`` above the lowest raw height on the straight line between
    the two tops; repeat until none is.

    Between two caps that line crosses the valley at their rims (a drop of most of the dome
    height, 10-20 mm); between two bumps of one cap it stays on the dome. The line is used rather
    than the watershed boundary because next to a taller cap the boundary runs along that cap's
    vertical margin, where the smoothed height of the lower side is lifted toward the band.
    Two tops on different pieces between cliffs (``patches``) are never merged: a button under a
    taller cap's rim meets it at a step, however little its top rises over the line's lowest cell."""
    tops = np.rint(tops).astype(int)
    while True:
        k = int(labels.max())
        if k < 2:
            return labels, tops.astype(float)
        top_h = smooth[tops[:, 0], tops[:, 1]]
        best: tuple[float, int, int] | None = None
        for i, j in _adjacent_pairs(labels):
            if patches is not None:
                pi, pj = patches[tuple(tops[i - 1])], patches[tuple(tops[j - 1])]
                if pi > 0 and pj > 0 and pi != pj:
                    continue
            n = int(np.ceil(np.linalg.norm(tops[i - 1] - tops[j - 1]))) + 2
            t = np.linspace(0.0, 1.0, n)[:, None]
            line = np.rint(tops[i - 1] * (1 - t) + tops[j - 1] * t).astype(int)
            saddle = float(raw[line[:, 0], line[:, 1]].min())
            low, high = (i, j) if top_h[i - 1] < top_h[j - 1] else (j, i)
            drop = top_h[low - 1] - saddle
            if drop < prominence_m and (best is None or drop < best[0]):
                best = (drop, low, high)
        if best is None:
            return labels, tops.astype(float)
        _, low, high = best
        labels[labels == low] = high
        labels[labels > low] -= 1
        tops = np.delete(tops, low - 1, axis=0)


# ----------------------------------------------------------------------------- cap model

def axis_of(tilt: np.ndarray) -> np.ndarray:
    """Unit axis from the fit's tilt parameters (the axis is [tx, ty, 1] normalised: always up)."""
    v = np.array([tilt[0], tilt[1], 1.0])
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class CapFit:
    """A fitted cap: ``params = [apex x, y, z, tilt x, tilt y, cap radius a, height / diameter]``."""

    params: np.ndarray

    @property
    def apex(self) -> np.ndarray:
        return self.params[:3]

    @property
    def axis(self) -> np.ndarray:
        return axis_of(self.params[3:5])

    @property
    def radius(self) -> float:
        return float(self.params[5])

    @property
    def height(self) -> float:
        return float(2.0 * self.params[5] * self.params[6])

    def underside_centre(self) -> np.ndarray:
        return self.apex - self.height * self.axis

    def residuals(self, points: np.ndarray) -> np.ndarray:
        return cap_residuals(self.params, points)

    def above_underside(self, points: np.ndarray) -> np.ndarray:
        """Height of each point above the cap's underside, along the axis (m)."""
        return (points - self.apex) @ self.axis + self.height


def cap_residuals(params: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance (m, outside positive) of each point to the cap surface of ``params``.

    ``params = [apex x, y, z, tilt x, tilt y, cap radius a, height ratio k]`` with cap height
    ``h = 2 a k``. Profile in the cap's frame (zz above the underside, r from the axis): a vertical
    band r = a for 0 <= zz <= b (b = MARGIN_FRACTION h), and a sphere of radius
    R = (a^2 + hd^2) / (2 hd) (hd = h - b) centred at zz = h - R for zz >= b: the shape of
    mushroom/geometry.py. The distance is to the nearer of the dome and the band (or their rims)."""
    apex, u = params[:3], axis_of(params[3:5])
    a = params[5]
    h = 2.0 * a * params[6]
    b = MARGIN_FRACTION * h
    hd = h - b
    R = (a * a + hd * hd) / (2.0 * hd)
    w = points - apex
    z = w @ u
    zz = z + h
    r = np.sqrt(np.maximum(np.einsum("ij,ij->i", w, w) - z * z, 0.0))
    zc = h - R
    rho = np.hypot(r, zz - zc)
    on_arc = zc + R * (zz - zc) / np.maximum(rho, 1e-12) >= b
    corner_top = np.hypot(r - a, zz - b)
    d_dome = np.where(on_arc, np.abs(rho - R), corner_top)
    corner_bottom = np.hypot(r - a, zz)
    d_band = np.where((zz >= 0) & (zz <= b), np.abs(r - a), np.minimum(corner_top, corner_bottom))
    inside = ((zz >= b) & (rho < R)) | ((zz >= 0) & (zz < b) & (r < a))
    return np.where(inside, -1.0, 1.0) * np.minimum(d_dome, d_band)


def _sphere_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares sphere: |p|^2 = 2 c.p + (R^2 - |c|^2)."""
    A = np.column_stack([2.0 * p, np.ones(len(p))])
    sol, *_ = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)
    c = sol[:3]
    return c, float(math.sqrt(max(sol[3] + c @ c, 1e-12)))


def initial_params(points: np.ndarray, top_xy: np.ndarray, area_m2: float, cfg: EstimateConfig) -> np.ndarray:
    """Start of the cap fit: the apex at the region's top, the radius of a disc of the region's
    plan area (the height map sees a cap's whole disc, less what a cluster neighbour hides), a
    typical height ratio, the axis vertical."""
    near = np.linalg.norm(points[:, :2] - top_xy, axis=1) < TOP_PATCH_M
    ztop = float(np.percentile(points[near, 2], 90)) if near.sum() >= 10 else float(points[:, 2].max())
    a = float(np.clip(math.sqrt(area_m2 / math.pi), 0.51 * cfg.min_cap_diameter_m, 0.49 * cfg.max_cap_diameter_m))
    return np.array([top_xy[0], top_xy[1], ztop, 0.0, 0.0, a, TYPICAL_HEIGHT_RATIO])


def fit_cap(points: np.ndarray, x0: np.ndarray, cfg: EstimateConfig, rng: np.random.Generator,
            rounds: int = 4, max_points: int = 2000, soft_start: bool = True,
            max_radius_m: float | None = None) -> tuple[CapFit, np.ndarray]:
    """Robust fit of the cap model; returns the fit and the mask of the points it used last.

    Scipy's bounded trust-region least squares on at most ``max_points`` points (a seeded
    subsample), in rounds: the first with a soft-L1 loss of scale ``s = fit_loss_m`` from the start
    (forgiving where the start is poor), then iteratively reweighted with the Cauchy loss, each
    round dropping points far from the previous fit or below the cap's underside (stems,
    neighbours) and weighting the rest by ``w = 1 / (1 + (r / s)^2)`` at the previous fit. The
    Cauchy weight redescends: a neighbour's points caught in a region barely pull the fit
    (soft-L1 alone let 5% of them drag a cap 15 deg over). Bounds: apex within 10 mm of the start,
    tilt, radius and height ratio in their ranges.

    A weak Gaussian prior on the tilt (std ``tilt_prior_deg``; mushrooms grow near upright) is one
    more residual, ``sigma_n tan(tilt) / tan(tilt_prior)`` per axis with ``sigma_n = fit_loss_m / 2``
    the point noise: it weighs like a single point, nothing where the margin band shows the axis,
    but it holds a cap seen only on its dome (a sphere has no axis) from sliding its apex round the
    sphere to a steep tilt. The trust-region steps use LSMR: the exact solver's SVD per step goes
    through a threaded BLAS that is ten times slower than one thread on problems this small on a
    shared machine."""
    lo = np.array([x0[0] - 0.01, x0[1] - 0.01, x0[2] - 0.01, -MAX_TILT, -MAX_TILT,
                   0.5 * cfg.min_cap_diameter_m, HEIGHT_RATIO[0]])
    hi = np.array([x0[0] + 0.01, x0[1] + 0.01, x0[2] + 0.01, MAX_TILT, MAX_TILT,
                   0.5 * cfg.max_cap_diameter_m if max_radius_m is None else
                   float(np.clip(max_radius_m, 0.5 * cfg.min_cap_diameter_m + 1e-6, 0.5 * cfg.max_cap_diameter_m)),
                   HEIGHT_RATIO[1]])
    prior = 0.5 * cfg.fit_loss_m / math.tan(math.radians(cfg.tilt_prior_deg)) if cfg.tilt_prior_deg > 0 else 0.0
    x = np.clip(x0, lo + 1e-9, hi - 1e-9)
    fit = CapFit(x)
    use = np.ones(len(points), dtype=bool)
    scale = np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-3, 1e-2])
    for round_ in range(rounds):
        idx = np.flatnonzero(use)
        if len(idx) < 20:
            break
        if len(idx) > max_points:
            idx = rng.choice(idx, max_points, replace=False)
        pts = points[idx]
        first = round_ == 0 and soft_start
        # sqrt of the Cauchy weight at the previous fit (1 in the soft-L1 round)
        sw = np.ones(len(pts)) if first else 1.0 / np.sqrt(1.0 + (fit.residuals(pts) / cfg.fit_loss_m) ** 2)

        def residuals(q: np.ndarray, pts: np.ndarray = pts, sw: np.ndarray = sw) -> np.ndarray:
            return np.concatenate([sw * cap_residuals(q, pts), prior * q[3:5]])

        res = least_squares(residuals, x, bounds=(lo, hi), x_scale=scale, tr_solver="lsmr",
                            loss="soft_l1" if first else "linear", f_scale=cfg.fit_loss_m,
                            max_nfev=100 if first else 50)
        x = res.x
        fit = CapFit(x)
        use = (np.abs(fit.residuals(points)) < GATE_M) & (fit.above_underside(points) > -BELOW_RIM_M)
    return fit, use


# ----------------------------------------------------------------------------- the estimator

def _score(fit: CapFit, points: np.ndarray, used: np.ndarray, rim_height_m: float, cfg: EstimateConfig,
           coverage: float = 1.0) -> float:
    """Confidence in [0, 1]: the share of the region's points on the fitted surface, times a
    plausibility factor (diameter in range, height ratio inside its bounds, the cap's rim well above
    the casing, enough points, its disc seen from above covered by data: ``_coverage``)."""
    if not len(points):
        return 0.0
    inlier = float(np.mean(np.abs(fit.residuals(points)) < INLIER_M))
    d = 2.0 * fit.radius
    plausible = 1.0 if cfg.min_cap_diameter_m < d < cfg.max_cap_diameter_m else 0.0
    k = fit.params[6]
    edge = RATIO_EDGE  # a ratio pinned at its bound is a fit that failed
    plausible *= float(np.clip((k - HEIGHT_RATIO[0]) / edge, 0.0, 1.0)
                       * np.clip((HEIGHT_RATIO[1] - k) / edge, 0.0, 1.0))
    plausible *= float(np.clip(rim_height_m / RIM_FULL_M, 0.0, 1.0))
    plausible *= float(np.clip(used.sum() / max(cfg.min_points, 1), 0.0, 1.0))
    plausible *= float(np.clip((coverage - COVER[0]) / (COVER[1] - COVER[0]), 0.0, 1.0))
    return float(np.clip(inlier, 0.0, 1.0) * plausible)


class Casing(Protocol):
    """What estimation needs of the casing: the height of points above it (m)."""

    def height(self, points: np.ndarray) -> np.ndarray: ...


def estimate_mushrooms(points: np.ndarray, cfg: EstimateConfig, seed: int = 0,
                       casing: Casing | None = None, cap_like: np.ndarray | None = None) -> list[Detection]:
    """Every mushroom on a fused cloud of a bed (world frame, z up: the height map looks down z).

    ``casing``: the casing the heights are measured from (a ``Plane``, ``ground``'s
    ``LocalCasing`` for a rough bed, or ``bedframe``'s ``CasingSurface`` for an uneven one);
    default, the RANSAC plane of the points. ``cap_like``: per point, whether its colour marks it
    as a cap (``colour.cap_like``; None without colours): a fit whose points are mostly not is
    casing shaped like a cap (a clump) and is dropped."""
    rng = np.random.default_rng(seed)
    if len(points) < 100:
        return []
    plane = casing if casing is not None else fit_casing_plane(points, cfg.plane_threshold_m, seed)[0]
    heights = plane.height(points)
    fg = heights > cfg.min_height_m
    reference = getattr(plane, "plane", None)
    low = np.zeros(len(points), dtype=bool)
    if reference is not None and cap_like is not None:
        # On a rough casing a cap-coloured point below min_height_m is a cap's or a stem's: the part
        # of a partly sunk cap that shows between the casing and that height. Such points split no
        # instances and start no fit; the refits take those on a cap's surface (``_assign``).
        low = np.asarray(cap_like, dtype=bool) & (heights > LOW_CAP_M) & ~fg
    if fg.sum() < cfg.min_points:
        return []
    keep = fg | low
    p, hgt, is_low = points[keep], heights[keep], low[keep]
    like = None if cap_like is None else np.asarray(cap_like, dtype=bool)[keep]
    if reference is not None:
        # A local casing surface (ground.LocalCasing) says what stands on the casing; the caps'
        # shapes are split on their heights above the bed's plane, which a surface interpolated
        # under a cap would tilt (a sunk cap's top would slide to its low side). A constant lift
        # keeps every such height above min_height_m, where the background's 0 lies below them.
        hgt = reference.height(p)
        hgt = hgt + max(0.0, cfg.min_height_m + 1e-6 - float(hgt[~is_low].min()))
    hmap = height_map(p[~is_low, :2], hgt[~is_low], cfg.grid_m)
    labels, tops = split_instances(hmap, cfg)
    iy, ix = hmap.cells(p[:, :2])
    point_label = np.where(is_low, 0, labels[iy, ix])
    contested = _contested(labels, CONTESTED_CELLS)[iy, ix]
    # Points well under the top surface of their cell: the stem under a cap, seen from the side.
    under_top = np.nan_to_num(hmap.height, nan=0.0)[iy, ix] - hgt > UNDER_TOP_M
    areas = np.bincount(labels.ravel(), minlength=int(labels.max()) + 1) * cfg.grid_m**2
    fits: list[CapFit] = []
    bounds: list[float] = []
    for lab in range(1, int(labels.max()) + 1):
        mine = point_label == lab
        if mine.sum() < cfg.min_points:
            continue
        x0 = initial_params(p[mine], tops[lab - 1], float(areas[lab]), cfg)
        # The first fit leaves out the cells next to another region: a cell there holds the top of
        # one cap and, below it, the edge of its neighbour. The refit below gets them back.
        # It also leaves out the points under the top surface well inside the cap's disc (a stem
        # seen from the side, which on a small cap outnumbers the cap and tips the fit over; the
        # model is the cap's outer surface only); the margin band, at the disc's edge, stays.
        dist = np.linalg.norm(p[:, :2] - x0[:2], axis=1)
        near = mine & ~contested & (dist < 1.5 * x0[5] + GATE_M) & ~(under_top & (dist < INTERIOR * x0[5]))
        # The plan area bounds the radius: a flat (open) cap's short margin hardly pins its rim, and
        # a dome can otherwise grow along its own sphere past the rim at no cost.
        a_max = max(RADIUS_SLACK * x0[5], x0[5] + 0.004)
        fit, _ = fit_cap(p[near], x0, cfg, rng, max_points=cfg.fit_max_points, max_radius_m=a_max)
        bounds.append(a_max)
        fits.append(fit)
    if not fits:
        return []
    # Reassign points near several caps to the surface they lie on, then refit.
    owner = _assign(p, fits)
    detections = []
    for i, first in enumerate(fits):
        hidden = under_top & (np.linalg.norm(p[:, :2] - first.apex[:2], axis=1) < INTERIOR * first.radius)
        mine = (owner == i) & ~hidden
        # Nor past the farthest of its points from its axis: no data says the cap reaches farther.
        w = p[mine] - first.apex
        reach = np.linalg.norm(w - np.outer(w @ first.axis, first.axis), axis=1)
        a_max = min(bounds[i], float(np.percentile(reach, 99)) + RIM_SLACK_M) if len(reach) else bounds[i]
        if mine.sum() < cfg.min_points:
            continue
        fit, used = fit_cap(p[mine], first.params, cfg, rng, rounds=2, max_points=cfg.fit_max_points,
                            soft_start=False, max_radius_m=a_max)
        # On a rough casing, points of a cap's colour vouch for it where its rim hides in the casing
        # (a partly sunk cap on a short stem); the rim's height is then no test of plausibility.
        vouched = reference is not None and like is not None and float(np.mean(like[mine])) >= CAP_COLOUR_SHARE

        def rim_of(f: CapFit, vouched: bool = vouched) -> float:
            r = _rim_height(plane, f)
            return max(r, RIM_FULL_M) if vouched else r

        score = _score(fit, p[mine], used, rim_of(fit), cfg, _coverage(fit, p))
        if fit.params[6] > HEIGHT_RATIO[1] - RATIO_EDGE:
            # Pinned at the deepest cap: the margin grew down onto what lies under a too-wide rim
            # (the fused surface under a big cap's edge, a stem). Start again narrower and upright.
            x1 = fit.params.copy()
            x1[3:5], x1[5], x1[6] = 0.0, RETRY_SHRINK * fit.radius, TYPICAL_HEIGHT_RATIO
            retry, r_used = fit_cap(p[mine], x1, cfg, rng, max_points=cfg.fit_max_points,
                                    max_radius_m=RETRY_SHRINK * fit.radius)
            r_score = _score(retry, p[mine], r_used, rim_of(retry), cfg, _coverage(retry, p))
            if r_score > score:
                fit, used, score = retry, r_used, r_score
        if like is not None and used.any() and float(np.mean(like[mine][used])) < CAP_COLOUR_SHARE:
            continue   # the colour of casing: a lump of it, not a cap
        detections.append(Detection(fit.apex.copy(), fit.axis, 2.0 * fit.radius, fit.height, score, int(used.sum())))
    detections = [d for d in detections if d.score >= cfg.min_score]
    return _suppress_duplicates(detections, cfg.peak_radius_m)


def _coverage(fit: CapFit, points: np.ndarray) -> float:
    """Share of the fitted cap's disc, seen from above, that the data cover: cells of
    ``COVER_CELL_M`` within ``COVER_RADIUS`` of its radius (in plan, about its apex) holding a point
    within ``GATE_M`` of its surface. The fused views all look down on a cap, so its top is seen
    whole; a fit spanning more than one small cap (two buttons under one dome) leaves most of
    its disc empty."""
    a = COVER_RADIUS * fit.radius
    n = max(1, math.ceil(a / COVER_CELL_M))
    centres = (np.arange(-n, n) + 0.5) * COVER_CELL_M
    disc = np.hypot(centres[:, None], centres[None, :]) < a
    rel = points[:, :2] - fit.apex[:2]
    near = np.all(np.abs(rel) < n * COVER_CELL_M, axis=1)
    near &= np.abs(fit.residuals(points)) < GATE_M if near.any() else near
    ij = np.floor(rel[near] / COVER_CELL_M).astype(int) + n
    covered = np.zeros(disc.shape, dtype=bool)
    covered[ij[:, 0], ij[:, 1]] = True
    return float((covered & disc).sum() / max(int(disc.sum()), 1))


def _rim_height(casing: Casing, fit: CapFit) -> float:
    """Height of the fitted cap's underside above the casing (m): under it, or on a local casing
    surface (``ground.LocalCasing``) above the lowest casing within ``SINK_RING_M`` of its rim: a
    partly sunk cap's rim lies under the casing on its high side, not on its low one."""
    under = fit.underside_centre()
    lowest = getattr(casing, "height_above_lowest", None)
    if lowest is None:
        return float(casing.height(under[None])[0])
    return float(lowest(under, fit.radius + SINK_RING_M))


def _contested(labels: np.ndarray, cells: int) -> np.ndarray:
    """Cells of a region within ``cells`` of a cell of another region (not of the background)."""
    size = 2 * cells + 1
    higher = ndimage.grey_dilation(labels, size=size) > labels
    lower = ndimage.grey_erosion(np.where(labels > 0, labels, np.iinfo(np.int32).max), size=size) < labels
    return (labels > 0) & (higher | lower)


def _assign(points: np.ndarray, fits: list[CapFit]) -> np.ndarray:
    """Index of the fit whose surface each point is nearest (-1: none within GATE_M)."""
    d = np.full((len(points), len(fits)), np.inf)
    for i, f in enumerate(fits):
        reach = np.linalg.norm(points[:, :2] - f.apex[:2], axis=1) < f.radius + 2 * GATE_M
        if reach.any():
            q = points[reach]
            r = np.abs(f.residuals(q))
            r[f.above_underside(q) < -BELOW_RIM_M] = np.inf
            d[reach, i] = r
    owner = np.argmin(d, axis=1)
    owner[d.min(axis=1) > GATE_M] = -1
    return owner


def _suppress_duplicates(dets: list[Detection], radius_m: float) -> list[Detection]:
    """Keep the best-scored of detections whose apexes lie closer than ``radius_m``."""
    keep: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        if all(np.linalg.norm(d.apex - k.apex) >= radius_m for k in keep):
            keep.append(d)
    return keep
