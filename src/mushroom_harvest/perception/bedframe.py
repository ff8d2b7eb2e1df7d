"""The bed frame of a user's data: the casing plane and the "up" side found from the points.

A cloud or a recording comes in any frame (the *input* frame). The *bed frame* has the casing
plane at z = 0 and z pointing to the side the mushrooms stand on; estimation runs there, and
``T_input_bed`` (4x4, ``p_input = T_input_bed @ p_bed``) maps its results back.

1. Plane: RANSAC (Open3D ``segment_plane``) on at most ``RANSAC_POINTS`` points, refined by least
   squares on the inliers.
2. Up: the side of the cameras when there are poses (a camera looks at the bed from above);
   otherwise the side with more points between ``min_height_m`` and ``UP_REACH_M`` off the plane
   (caps stand on the casing; what lies under it is outliers); otherwise, a bare casing, the side
   the cloud's normals point to (a fused surface's normals point out of it, to where it was seen
   from); otherwise the input's +z side.
3. In-plane axes: along the sides of the smallest rectangle round the casing points (a bed's
   edges), the side nearest to the input's x (or y, when x is nearly normal to the plane), so an
   input that already is a bed frame comes back unchanged; the origin is the centre of the
   casing inliers' extent, on the plane.

An uneven casing (slopes, bumps of a few millimetres) is not a plane: ``fit_casing_surface`` grids
the casing height ``z = s(x, y)`` in the bed frame (per-cell medians of the casing points, those near
the plane, refined in rounds with a shrinking band so that stems and cap rims drop out; cells under
caps interpolated from around them), and heights above the casing are then measured from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..config import ConfigError
from .estimate import Detection, Plane

RANSAC_POINTS = 200_000     # the plane is found on a seeded subsample of this many points
UP_REACH_M = 0.25           # cap points lie at most this far above the casing (m)
MIN_CASING_FRACTION = 0.05  # a plane holding fewer of the points is not a casing


@dataclass(frozen=True)
class BedFrame:
    """Where the bed frame is in the input frame, and how it was found."""

    T_input_bed: np.ndarray          # (4, 4), metres
    plane_input: Plane               # the casing plane in the input frame, unit normal up
    up_from: str                     # "cameras", "points", "normals" or "input z"
    casing_fraction: float           # share of the points on the plane (RANSAC inliers)

    @property
    def T_bed_input(self) -> np.ndarray:
        return invert(self.T_input_bed)

    def to_bed(self, points: np.ndarray) -> np.ndarray:
        return apply(self.T_bed_input, points)

    def to_input(self, points: np.ndarray) -> np.ndarray:
        return apply(self.T_input_bed, points)


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def apply(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=float) @ t[:3, :3].T + t[:3, 3]


def transform_detection(d: Detection, t: np.ndarray) -> Detection:
    """A detection moved by the rigid transform ``t`` (apex moved, axis rotated)."""
    return replace(d, apex=apply(t, d.apex[None])[0], axis=t[:3, :3] @ d.axis)


def find_bed_frame(points: np.ndarray, threshold_m: float, min_height_m: float, seed: int = 0,
                   camera_centres: Sequence[np.ndarray] | None = None, normals: np.ndarray | None = None,
                   where: str = "input") -> BedFrame:
    """The bed frame of a cloud in the input frame (metres); ConfigError when no plane holds at
    least ``MIN_CASING_FRACTION`` of the points."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    n = len(points)
    pick = rng.choice(n, RANSAC_POINTS, replace=False) if n > RANSAC_POINTS else np.arange(n)
    sample = points[pick]
    o3d.utility.random.seed(seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample))
    _, idx = pc.segment_plane(distance_threshold=threshold_m, ransac_n=3, num_iterations=1000)
    idx = np.asarray(idx, dtype=int)
    fraction = len(idx) / len(sample)
    if fraction < MIN_CASING_FRACTION:
        raise ConfigError(f"{where}: no casing plane: the best plane holds {100 * fraction:.1f}% of the points "
                          f"(at least {100 * MIN_CASING_FRACTION:.0f}% needed)")
    inl = sample[idx]
    centre = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
    normal = vt[2] / np.linalg.norm(vt[2])
    h = (sample - centre) @ normal
    up_from = "input z"
    sign = 1.0 if normal[2] >= 0 else -1.0
    if camera_centres is not None and len(camera_centres):
        side = float(np.median([(np.asarray(c) - centre) @ normal for c in camera_centres]))
        sign, up_from = (1.0 if side > 0 else -1.0), "cameras"
    else:
        above = int(np.count_nonzero((h > min_height_m) & (h < UP_REACH_M)))
        below = int(np.count_nonzero((h < -min_height_m) & (h > -UP_REACH_M)))
        if max(above, below) >= 100 and max(above, below) >= 2 * min(above, below):
            sign, up_from = (1.0 if above > below else -1.0), "points"
        elif normals is not None and len(normals) == n:
            m = float(np.mean(normals[pick][idx] @ normal))
            if abs(m) > 0.2:
                sign, up_from = (1.0 if m > 0 else -1.0), "normals"
    normal = sign * normal
    ex = np.eye(3)[0] if abs(normal[0]) < 0.9 else np.eye(3)[1]
    x = ex - (ex @ normal) * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    # Along the edges of the casing's smallest enclosing rectangle (a bed's sides), the edge
    # direction nearest to the input's x: an input already square to its bed keeps its axes.
    angle = _rectangle_angle(np.column_stack([(inl - centre) @ x, (inl - centre) @ y]))
    x, y = np.cos(angle) * x + np.sin(angle) * y, -np.sin(angle) * x + np.cos(angle) * y
    rot = np.column_stack([x, y, normal])
    local = (inl - centre) @ rot
    lo, hi = np.percentile(local[:, :2], 1, axis=0), np.percentile(local[:, :2], 99, axis=0)
    origin = centre + rot[:, :2] @ (0.5 * (lo + hi))
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = origin
    return BedFrame(t, Plane(normal, -float(normal @ origin)), up_from, float(fraction))


def _rectangle_angle(xy: np.ndarray, max_points: int = 50_000) -> float:
    """Rotation in (-45, 45] deg that turns the x axis onto a side of the points' smallest-area
    enclosing rectangle (rotating calipers over the convex hull's edges)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(xy) > max_points:
        xy = xy[np.random.default_rng(0).choice(len(xy), max_points, replace=False)]
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2)
    best, best_area = 0.0, np.inf
    for a in np.unique(np.round(angles, 6)):
        c, s = np.cos(a), np.sin(a)
        u, v = hull @ np.array([c, s]), hull @ np.array([-s, c])
        area = np.ptp(u) * np.ptp(v)
        if area < best_area - 1e-12:
            best, best_area = float(a), float(area)
    return best - np.pi / 2 if best > np.pi / 4 else best


@dataclass(frozen=True)
class CasingSurface:
    """An uneven casing in the bed frame: heights ``z = s(x, y)`` on a grid of ``cell_m`` cells
    (lower corner ``origin``), read by bilinear interpolation (clamped at the edges). ``height`` is
    what ``Plane.height`` is: the height of points above the casing (vertical; a casing's slopes
    are gentle)."""

    heights: np.ndarray      # (nx, ny) casing height at the cell centres (m)
    origin: np.ndarray       # (2,) xy of cell (0, 0)'s lower corner (m)
    cell_m: float

    def surface(self, xy: np.ndarray) -> np.ndarray:
        if self.heights.size == 1:
            return np.full(len(xy), float(self.heights.ravel()[0]))
        f = (np.asarray(xy, dtype=float) - self.origin) / self.cell_m - 0.5
        n = np.array(self.heights.shape)
        f = np.clip(f, 0.0, n - 1.0)
        i0 = np.minimum(np.floor(f).astype(int), np.maximum(n - 2, 0))
        w = f - i0
        i1 = np.minimum(i0 + 1, n - 1)
        h = self.heights
        return ((1 - w[:, 0]) * (1 - w[:, 1]) * h[i0[:, 0], i0[:, 1]] + w[:, 0] * (1 - w[:, 1]) * h[i1[:, 0], i0[:, 1]]
                + (1 - w[:, 0]) * w[:, 1] * h[i0[:, 0], i1[:, 1]] + w[:, 0] * w[:, 1] * h[i1[:, 0], i1[:, 1]])

    def height(self, points: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points)
        return points[:, 2] - self.surface(points[:, :2])


MIN_CELL_POINTS = 8   # a cell needs this many casing points for its own median


def _grid_surface(pts: np.ndarray, origin: np.ndarray, shape: tuple[int, int], cell_m: float) -> np.ndarray:
    """Median casing height per cell; cells with too few points (under caps) filled from the
    others: grown in from their neighbours ring by ring, then relaxed (Jacobi iterations of the
    neighbour mean, the seen cells held) toward a smooth membrane; then a light 3 x 3 smoothing."""
    from scipy import ndimage

    ij = np.clip(np.floor((pts[:, :2] - origin) / cell_m).astype(int), 0, np.array(shape) - 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    order = np.argsort(flat, kind="stable")
    flat, z = flat[order], pts[order, 2]
    cells, start, count = np.unique(flat, return_index=True, return_counts=True)
    grid = np.full(shape[0] * shape[1], np.nan)
    for c, s0, n in zip(cells, start, count, strict=True):
        if n >= MIN_CELL_POINTS:
            grid[c] = np.median(z[s0:s0 + n])
    grid = grid.reshape(shape)
    seen = np.isfinite(grid)
    if not seen.any():
        return np.zeros(shape)
    have = seen.copy()
    vals = np.where(seen, grid, 0.0)
    while not have.all():
        num = ndimage.uniform_filter(vals, size=3, mode="nearest")
        den = ndimage.uniform_filter(have.astype(float), size=3, mode="nearest")
        new = ~have & (den > 1e-9)
        vals[new] = num[new] / den[new]
        have |= new
    for _ in range(30):
        mean = ndimage.uniform_filter(vals, size=3, mode="nearest")
        vals = np.where(seen, vals, mean)
    return ndimage.uniform_filter(vals, size=3, mode="nearest")


def fit_casing_surface(points_bed: np.ndarray, cell_m: float, band_m: float, threshold_m: float,
                       seed: int = 0, max_points: int = 400_000) -> CasingSurface:
    """The casing height over the bed (bed frame) from the points within ``band_m`` of z = 0: a
    grid of per-cell medians, in four rounds whose band shrinks from ``band_m`` to
    ``threshold_m`` about the last surface (points of stems and rims stand higher and drop out);
    cells under caps, where no casing is seen, are interpolated from around them. ``cell_m = 0``:
    the plane z = 0 itself."""
    if cell_m <= 0:
        return CasingSurface(np.zeros((1, 1)), np.zeros(2), 1.0)
    near = np.abs(points_bed[:, 2]) < band_m
    cand = points_bed[near]
    if len(cand) > max_points:
        cand = cand[np.random.default_rng(seed).choice(len(cand), max_points, replace=False)]
    if len(cand) < MIN_CELL_POINTS:
        return CasingSurface(np.zeros((1, 1)), np.zeros(2), 1.0)
    lo = points_bed[:, :2].min(axis=0)
    shape = tuple(int(v) for v in np.ceil((points_bed[:, :2].max(axis=0) - lo) / cell_m).clip(1) + 0)
    surf = CasingSurface(np.zeros(shape), lo, cell_m)
    for band in np.geomspace(band_m, max(threshold_m, 1e-4), 4):
        use = np.abs(surf.height(cand)) < band
        if use.sum() < MIN_CELL_POINTS:
            break
        surf = CasingSurface(_grid_surface(cand[use], lo, shape, cell_m), lo, cell_m)
    return surf
