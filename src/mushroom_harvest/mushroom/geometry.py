"""Shape and mass properties of a mushroom: a cylindrical stem under a spherical-cap dome.

Frame: the mushroom's local frame has its origin where the stem axis meets the casing surface,
+z along the stem axis. The stem spans ``0 <= z <= stem_height``; the cap's flat underside lies at
``z = stem_height`` and its apex at ``z = stem_height + cap_height``.

The cap is a spherical dome on a short cylindrical *margin*: the lowest ``MARGIN_FRACTION`` of
the cap height is a vertical band of the full cap diameter, the rest is the part of a sphere of
radius ``R = (a^2 + hd^2) / (2 hd)`` above a cutting plane (``a`` the cap radius, ``hd`` the dome
height), which requires ``hd <= a``. The band stands for the thick, in-curled margin of a button
mushroom: it is where a picker's fingers (and the gripper's pads) hold the cap, and its vertical
side means a squeeze there has no component that pushes the cap out of the grip, as a sharp dome
rim would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MassProperties:
    """Mass, centre of mass (local frame) and principal inertia about the centre of mass."""

    mass_kg: float
    com_m: np.ndarray          # (3,)
    inertia_kg_m2: np.ndarray  # (3,) diagonal, about the COM, axes of the local frame


MARGIN_FRACTION = 0.25


def margin_height(cap_height_m: float) -> float:
    """Height of the cap's vertical margin band (m)."""
    return MARGIN_FRACTION * cap_height_m


def sphere_radius(cap_diameter_m: float, cap_height_m: float) -> float:
    """Radius of the sphere the dome is cut from."""
    a, h = cap_diameter_m / 2.0, cap_height_m - margin_height(cap_height_m)
    return (a * a + h * h) / (2.0 * h)


def cap_profile_radius(z_above_base: np.ndarray, cap_diameter_m: float, cap_height_m: float) -> np.ndarray:
    """Radius of the cap at height ``z`` above its flat underside (0 <= z <= h)."""
    z = np.asarray(z_above_base, dtype=float)
    R = sphere_radius(cap_diameter_m, cap_height_m)
    centre = cap_height_m - R  # sphere centre relative to the cap underside
    dome = np.sqrt(np.clip(R * R - (z - centre) ** 2, 0.0, None))
    return np.where(z <= margin_height(cap_height_m), cap_diameter_m / 2.0, np.minimum(dome, cap_diameter_m / 2.0))


def cap_points(cap_diameter_m: float, cap_height_m: float, z0: float, rings: int = 6,
               segments: int = 24) -> np.ndarray:
    """Points on the dome surface and its rim (for a convex-hull collision/visual mesh)."""
    b = margin_height(cap_height_m)
    pts = []
    for i in range(-1, rings + 1):
        z = 0.0 if i < 0 else b + (cap_height_m - b) * i / rings
        r = float(cap_profile_radius(np.array(z), cap_diameter_m, cap_height_m))
        if r < 1e-6:
            pts.append((0.0, 0.0, z0 + z))
            continue
        for k in range(segments):
            phi = 2.0 * math.pi * k / segments
            pts.append((r * math.cos(phi), r * math.sin(phi), z0 + z))
    return np.asarray(pts)


def _solid_slices(stem_d: float, stem_h: float, cap_d: float, cap_h: float, density: float,
                  n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thin discs (z centre, radius, mass) that make up the solid, for exact-enough integrals."""
    zs_stem = (np.arange(n) + 0.5) / n * stem_h
    rs_stem = np.full(n, stem_d / 2.0)
    dz_stem = stem_h / n
    zc = (np.arange(n) + 0.5) / n * cap_h
    rs_cap = cap_profile_radius(zc, cap_d, cap_h)
    dz_cap = cap_h / n
    z = np.concatenate([zs_stem, stem_h + zc])
    r = np.concatenate([rs_stem, rs_cap])
    m = density * math.pi * r**2 * np.concatenate([np.full(n, dz_stem), np.full(n, dz_cap)])
    return z, r, m


def mass_properties(stem_diameter_m: float, stem_height_m: float, cap_diameter_m: float,
                    cap_height_m: float, density_kg_m3: float, part: str = "all") -> MassProperties:
    """Mass properties of the solid mushroom (``part``: "all", "stem" or "cap") by integration
    over thin discs."""
    z, r, m = _solid_slices(stem_diameter_m, stem_height_m, cap_diameter_m, cap_height_m, density_kg_m3)
    if part != "all":
        keep = (z < stem_height_m) if part == "stem" else (z >= stem_height_m)
        z, r, m = z[keep], r[keep], m[keep]
    mass = float(m.sum())
    zc = float((m * z).sum() / mass)
    ixx = float((m * (r**2 / 4.0 + (z - zc) ** 2)).sum())
    izz = float((m * r**2 / 2.0).sum())
    return MassProperties(mass, np.array([0.0, 0.0, zc]), np.array([ixx, ixx, izz]))


def volume_m3(stem_diameter_m: float, stem_height_m: float, cap_diameter_m: float,
              cap_height_m: float) -> float:
    """Closed form: stem cylinder, margin band, and spherical dome ``pi hd^2 (3R - hd) / 3``."""
    R = sphere_radius(cap_diameter_m, cap_height_m)
    b = margin_height(cap_height_m)
    hd = cap_height_m - b
    dome = math.pi * hd**2 * (3.0 * R - hd) / 3.0
    band = math.pi * cap_diameter_m**2 / 4.0 * b
    return math.pi * stem_diameter_m**2 / 4.0 * stem_height_m + band + dome
