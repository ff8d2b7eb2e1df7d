"""The mushroom bed as data: the bed file format, its validation, and a seeded bed generator.

Bed file (YAML or JSON), the contract later stages and users' own tools rely on::

    bed: {size: [0.30, 0.30], casing_height: 0.0}   # m; the casing surface is z = casing_height
    # optional: a rough casing, z = casing_height + relief(x, y) (casing.py; docs/beds.md)
    #   casing: {kind: rough, amplitude_m: 0.01, wavelength_m: 0.08, clumps: 6, clump_size_m: 0.03, seed: 3}
    mushrooms:
      - id: 0
        position: [0.02, -0.01, 0.0]   # m, world: where the stem axis meets the casing surface
                                       # (on a rough casing: within 1 mm of its height there)
        orientation: [0, 0, 0, 1]      # quaternion x y z w; the stem axis is the local +z
        cap_diameter: 0.045            # m
        cap_height: 0.020              # m, underside to apex; a dome on a short vertical margin
                                       # (mushroom/geometry.py), at most 0.6 * cap_diameter
        stem_diameter: 0.015           # m, smaller than the cap
        stem_height: 0.030             # m, casing surface to the underside of the cap
        mass: 0.020                    # kg, optional (else density * volume)
        young_modulus_Pa: 3.0e4        # optional per-mushroom material values, named as in
                                       # the configuration's `mushroom` section

The bed is centred on the world origin: it spans ``[-size_x/2, size_x/2] x [-size_y/2, size_y/2]``.
The cap apex is ``position + axis * (stem_height + cap_height)``; later stages report poses by it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from .casing import CASING_MARGIN_M, FLAT, BedSurface, Casing, parse_casing
from .config import MATERIAL_KEYS, ConfigError, MushroomConfig, build_section, check_value, read_yaml
from .mushroom.geometry import MassProperties, mass_properties


@dataclass(frozen=True)
class MushroomSpec:
    """One mushroom of a bed: pose, size, optional mass and material overrides."""

    id: int
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    cap_diameter: float
    cap_height: float
    stem_diameter: float
    stem_height: float
    mass: float | None = None
    material: dict[str, float] = field(default_factory=dict)
    #: where the fingers hold the cap, up the stem axis from the root (m); None: the middle of its
    #: margin band (``task.grip_height``). Set on a master's target whose rim is near a rough casing.
    grip_height_m: float | None = None

    @property
    def axis(self) -> np.ndarray:
        """Unit stem axis in the world frame (local +z)."""
        return Rotation.from_quat(self.orientation).apply([0.0, 0.0, 1.0])

    @property
    def apex(self) -> np.ndarray:
        """Top of the cap on the stem axis, in the world frame."""
        return np.asarray(self.position) + self.axis * (self.stem_height + self.cap_height)

    @property
    def cap_base_centre(self) -> np.ndarray:
        """Centre of the cap's underside (top of the stem), world frame."""
        return np.asarray(self.position) + self.axis * self.stem_height

    @property
    def tilt_deg(self) -> float:
        return math.degrees(math.acos(float(np.clip(self.axis[2], -1.0, 1.0))))

    def material_config(self, base: MushroomConfig) -> MushroomConfig:
        """The configuration's material with this mushroom's overrides applied."""
        if not self.material:
            return base
        return build_section(MushroomConfig, self.material, f"mushroom {self.id}", base=base)

    def mass_properties(self, mat: MushroomConfig, part: str = "all") -> MassProperties:
        """Mass properties of the whole mushroom or of one ``part`` ("stem", "cap"), in the
        mushroom's local frame; a given ``mass`` rescales the density-based solid."""
        dims = (self.stem_diameter, self.stem_height, self.cap_diameter, self.cap_height, mat.density_kg_m3)
        whole = mass_properties(*dims)
        props = whole if part == "all" else mass_properties(*dims, part=part)
        if self.mass is None:
            return props
        scale = self.mass / whole.mass_kg
        return MassProperties(props.mass_kg * scale, props.com_m, props.inertia_kg_m2 * scale)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": self.id, "position": [float(v) for v in self.position],
            "orientation": [float(v) for v in self.orientation],
            "cap_diameter": self.cap_diameter, "cap_height": self.cap_height,
            "stem_diameter": self.stem_diameter, "stem_height": self.stem_height,
        }
        if self.mass is not None:
            out["mass"] = self.mass
        if self.grip_height_m is not None:
            out["grip_height_m"] = self.grip_height_m
        out.update(self.material)
        return out


@dataclass(frozen=True)
class Bed:
    """The bed: its size (m, centred on the origin), the casing's mean height and its shape."""

    size: tuple[float, float] = (0.30, 0.30)
    casing_height: float = 0.0
    casing: Casing = FLAT

    @property
    def surface(self) -> BedSurface:
        """The casing surface ``z = casing_height + relief(x, y)`` (flat: no relief)."""
        return BedSurface(self.casing, tuple(self.size), float(self.casing_height))

    def height_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """World height of the casing at ``(x, y)`` (m)."""
        return self.surface.height_at(x, y)

    def to_dict(self) -> dict[str, Any]:
        """The ``bed`` mapping; ``casing`` only when it is not flat (flat files stay as they were)."""
        out: dict[str, Any] = {"size": list(self.size), "casing_height": self.casing_height}
        if not self.casing.is_flat:
            out["casing"] = self.casing.to_dict()
        return out


@dataclass(frozen=True)
class Scene:
    """A bed and its mushrooms."""

    bed: Bed
    mushrooms: tuple[MushroomSpec, ...]

    def by_id(self, mushroom_id: int) -> MushroomSpec:
        for m in self.mushrooms:
            if m.id == mushroom_id:
                return m
        raise ConfigError(f"no mushroom with id {mushroom_id} (ids: {[m.id for m in self.mushrooms]})")

    def to_dict(self) -> dict[str, Any]:
        return {"bed": self.bed.to_dict(), "mushrooms": [m.to_dict() for m in self.mushrooms]}

    def save(self, path: str | Path) -> None:
        path = Path(path)
        data = self.to_dict()
        if path.suffix.lower() == ".json":
            path.write_text(json.dumps(data, indent=2))
        else:
            path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


# ----------------------------------------------------------------------------- parsing

_SIZE_RANGES = {  # key: (lo, hi) in metres, lo exclusive
    "cap_diameter": (0.0, 0.2), "cap_height": (0.0, 0.1),
    "stem_diameter": (0.0, 0.1), "stem_height": (0.0, 0.2),
}
MAX_CAP_HEIGHT_RATIO = 0.6  # the dome above the margin must not exceed a hemisphere
_MUSHROOM_KEYS = ("id", "position", "orientation", *_SIZE_RANGES, "mass", "grip_height_m", *MATERIAL_KEYS)


def _vector(where: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{where} = {value!r}: must be a list of {n} numbers")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where} = {value!r}: must be a list of {n} finite numbers")
        out.append(float(v))
    return tuple(out)


def _positive(where: str, value: Any, lo: float, hi: float) -> float:
    return check_value(where, value, float, {"lo": lo, "hi": hi, "lo_open": True})


def parse_mushroom(data: Any, where: str) -> MushroomSpec:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    for key in data:
        if key not in _MUSHROOM_KEYS:
            raise ConfigError(f"{where}.{key}: unknown key (allowed: {', '.join(_MUSHROOM_KEYS)})")
    for key in ("id", "position", *_SIZE_RANGES):
        if key not in data:
            raise ConfigError(f"{where}: missing required key '{key}'")
    mid = data["id"]
    if isinstance(mid, bool) or not isinstance(mid, int):
        raise ConfigError(f"{where}.id = {mid!r}: must be a whole number")
    pos = _vector(f"{where}.position", data["position"], 3)
    quat = _vector(f"{where}.orientation", data.get("orientation", [0, 0, 0, 1]), 4)
    norm = math.sqrt(sum(q * q for q in quat))
    if norm < 1e-9:
        raise ConfigError(f"{where}.orientation = {list(quat)}: a quaternion must not be zero")
    if abs(norm - 1.0) > 1e-12:   # a unit quaternion as written stays bit for bit what it was (a resume's
        quat = tuple(q / norm for q in quat)   # replay of a generated bed must start from the very same bed)
    sizes = {k: _positive(f"{where}.{k}", data[k], lo, hi) for k, (lo, hi) in _SIZE_RANGES.items()}
    if sizes["cap_height"] > MAX_CAP_HEIGHT_RATIO * sizes["cap_diameter"] + 1e-12:
        raise ConfigError(f"{where}.cap_height = {sizes['cap_height']}: must be <= {MAX_CAP_HEIGHT_RATIO} * "
                          f"cap_diameter = {MAX_CAP_HEIGHT_RATIO * sizes['cap_diameter']:.4g} (a dome on its margin)")
    if sizes["stem_diameter"] >= sizes["cap_diameter"]:
        raise ConfigError(f"{where}.stem_diameter = {sizes['stem_diameter']}: must be < cap_diameter "
                          f"= {sizes['cap_diameter']}")
    mass = None if data.get("mass") is None else _positive(f"{where}.mass", data["mass"], 0.0, 5.0)
    grip = data.get("grip_height_m")
    if grip is not None:
        grip = _positive(f"{where}.grip_height_m", grip, 0.0, sizes["stem_height"] + sizes["cap_height"])
    material = {k: data[k] for k in MATERIAL_KEYS if k in data}
    spec = MushroomSpec(id=mid, position=pos, orientation=quat, mass=mass, material=material, grip_height_m=grip,
                        **sizes)
    spec.material_config(MushroomConfig())  # validate the overrides now, with a clear line
    return spec


def scene_from_dict(data: Any, where: str = "bed") -> Scene:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping with 'bed' and 'mushrooms'")
    for key in data:
        if key not in ("bed", "mushrooms"):
            raise ConfigError(f"{where}: unknown key '{key}' (allowed: bed, mushrooms)")
    bed_data = data.get("bed", {}) or {}
    if not isinstance(bed_data, dict):
        raise ConfigError(f"{where}: bed: expected a mapping, got {bed_data!r}")
    for key in bed_data:
        if key not in ("size", "casing_height", "casing"):
            raise ConfigError(f"{where}: bed.{key}: unknown key (allowed: size, casing_height, casing)")
    size = _vector(f"{where}: bed.size", bed_data.get("size", [0.3, 0.3]), 2)
    for s in size:
        if s <= 0 or s > 10:
            raise ConfigError(f"{where}: bed.size = {list(size)}: each side must be 0 < x <= 10 (m)")
    height = bed_data.get("casing_height", 0.0)
    height = check_value(f"{where}: bed.casing_height", height, float, {"lo": -10.0, "hi": 10.0})
    casing = FLAT if bed_data.get("casing") is None else parse_casing(bed_data["casing"], f"{where}: bed.casing")
    bed = Bed(size=size, casing_height=height, casing=casing)
    items = data.get("mushrooms", [])
    if not isinstance(items, list):
        raise ConfigError(f"{where}: mushrooms: expected a list, got {type(items).__name__}")
    mushrooms = tuple(parse_mushroom(m, f"{where}: mushrooms[{i}]") for i, m in enumerate(items))
    ids = [m.id for m in mushrooms]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ConfigError(f"{where}: mushrooms: duplicate id(s) {dup}")
    if not casing.is_flat:
        for i, m in enumerate(mushrooms):
            check_on_surface(bed, m, f"{where}: mushrooms[{i}]")
    return Scene(bed, mushrooms)


# ----------------------------------------------------------------------------- mushrooms on the casing

POSITION_TOL_M = 1e-3   # a rough bed's mushroom position must lie this close to the casing surface
CAP_CLEARANCE_M = 1e-3  # generated caps and stem shapes clear the casing by this (> the grid's error)
SINK_RING_M = 0.015     # ``sink_depth_m`` looks at the casing up to this far outside the cap's rim
_RIM_SEGMENTS = 24


def _disk(radius: float, rings: int, segments: int = _RIM_SEGMENTS) -> np.ndarray:
    """Points on a disk (rings of ``segments`` points at ``radius * k / rings`` and the centre), (n, 2)."""
    phi = 2.0 * math.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    pts = [np.zeros((1, 2))] + [radius * k / rings * ring for k in range(1, rings + 1)]
    return np.concatenate(pts)


def _in_underside_plane(spec: MushroomSpec, local_xy: np.ndarray) -> np.ndarray:
    """World points of the cap's underside plane (local ``z = stem_height``) at local ``(x, y)``."""
    local = np.column_stack([local_xy, np.full(len(local_xy), spec.stem_height)])
    return np.asarray(spec.position) + Rotation.from_quat(spec.orientation).apply(local)


def cap_clearance_m(bed: Bed, spec: MushroomSpec) -> float:
    """How far the cap's underside (its lowest face) stays above the casing, at its closest (m);
    negative where the casing reaches into the cap."""
    pts = _in_underside_plane(spec, _disk(spec.cap_diameter / 2.0, 4))
    return float(np.min(pts[:, 2] - bed.height_at(pts[:, 0], pts[:, 1])))


def _casing_above_underside(bed: Bed, spec: MushroomSpec) -> float:
    """The highest the casing on the ring beside the cap stands above its underside plane (m, signed)."""
    r = spec.cap_diameter / 2.0
    phi = 2.0 * math.pi * np.arange(_RIM_SEGMENTS) / _RIM_SEGMENTS
    radii = np.linspace(r + 1e-3, r + SINK_RING_M, 4)
    local = (radii[:, None, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)[None]).reshape(-1, 2)
    pts = _in_underside_plane(spec, local)
    return float(np.max(bed.height_at(pts[:, 0], pts[:, 1]) - pts[:, 2]))


def sink_depth_m(bed: Bed, spec: MushroomSpec) -> float:
    """How far the casing next to the cap (a ring from 1 mm to SINK_RING_M outside its rim, in its
    underside plane) rises, at its highest, above that plane (m, >= 0): a cap "partly sunk" in
    the casing shows only its top ``cap_height - sink_depth_m`` above the casing beside it."""
    return max(_casing_above_underside(bed, spec), 0.0)


def stem_contact_gap_m(bed: Bed, spec: MushroomSpec, gap_m: float) -> float:
    """Where an engine starts the stem's collision shape, up the axis from the root (m): the
    configured ``gap_m`` (at most half the stem), and on a rough casing high enough that the
    shape's bottom clears the casing under the stem's shadow (radius plus its lean) by
    CAP_CLEARANCE_M, at most 0.9 stem_height. The root joint, not a contact, carries the mushroom."""
    gap = min(gap_m, 0.5 * spec.stem_height)
    if bed.casing.is_flat:
        return gap
    axis = spec.axis
    lean = spec.stem_height * math.sqrt(max(1.0 - axis[2] ** 2, 0.0))
    xy = np.asarray(spec.position[:2]) + _disk(spec.stem_diameter / 2.0 + lean, 3)
    rise = float(np.max(bed.height_at(xy[:, 0], xy[:, 1]))) - spec.position[2]
    tilt_drop = spec.stem_diameter / 2.0 * math.sqrt(max(1.0 - axis[2] ** 2, 0.0))  # the bottom rim's low side
    need = (rise + tilt_drop + CAP_CLEARANCE_M) / max(axis[2], 1e-6)
    return min(max(gap, need), 0.9 * spec.stem_height)


def check_on_surface(bed: Bed, spec: MushroomSpec, where: str) -> None:
    """A rough bed's mushroom: on the modelled casing, its position on the surface (within
    POSITION_TOL_M), and its cap clear of the casing; else one ConfigError line."""
    x, y, z = spec.position
    hx, hy = bed.surface.half_extent_m
    if abs(x) > hx or abs(y) > hy:
        raise ConfigError(f"{where}.position = {list(spec.position)}: outside the casing (|x| <= {hx:.3g}, "
                          f"|y| <= {hy:.3g} m: the bed plus {CASING_MARGIN_M} m)")
    surface_z = float(bed.height_at(x, y))
    if abs(z - surface_z) > POSITION_TOL_M:
        raise ConfigError(f"{where}.position = {list(spec.position)}: z must be the casing height there, "
                          f"{surface_z:.6f} m (+-{POSITION_TOL_M * 1e3:g} mm): where the stem meets the casing")
    clear = cap_clearance_m(bed, spec)
    if clear < 0.0:
        raise ConfigError(f"{where}: the casing reaches {-clear * 1e3:.1f} mm into the cap's underside; "
                          f"stem_height = {spec.stem_height} must be at least {spec.stem_height - clear:.4f} m here")


def load_scene(path: str | Path) -> Scene:
    return scene_from_dict(read_yaml(path), where=str(path))


def default_mushroom(position: tuple[float, float, float] = (0.0, 0.0, 0.0), **sizes: float) -> MushroomSpec:
    """The harvest-size mushroom used when no bed is given (45 mm cap, 15 mm stem)."""
    values = {"cap_diameter": 0.045, "cap_height": 0.020, "stem_diameter": 0.015, "stem_height": 0.030}
    values.update(sizes)
    return MushroomSpec(id=0, position=position, orientation=(0.0, 0.0, 0.0, 1.0), **values)


def single_mushroom_scene(**sizes: float) -> Scene:
    return Scene(Bed(), (default_mushroom(**sizes),))


# ----------------------------------------------------------------------------- generator

def _footprint_radius(cap_diameter: float, cap_height: float, tilt_rad: float) -> float:
    """Bound on how far a tilted cap reaches in xy from its underside centre: the cap lies in a
    cylinder of radius d/2 and height h along its axis, whose shadow reaches d/2 + h sin(tilt)."""
    return cap_diameter / 2.0 + cap_height * math.sin(tilt_rad)


def _footprint(spec: MushroomSpec) -> float:
    return _footprint_radius(spec.cap_diameter, spec.cap_height, math.radians(spec.tilt_deg))


#: the rough casing a generated rough bed gets (its seed replaced by the bed's)
ROUGH_CASING = Casing(kind="rough")
_PIN_STREAM = 0x919  # mixed into the bed's seed for the pins: the harvest-size caps stay as without pins
MIN_SUNK_STEM_M = 0.004  # a partly sunk cap's visible stem is at least this long (the stem shape's gap)
SUNK_ATTEMPTS = 400      # placements tried for a partly sunk cap before it grows as an ordinary one


@dataclass(frozen=True)
class BedGenerator:
    """Realistic beds. Harvest sizes: caps 35-55 mm, stems 10-20 mm thick and 25-45 mm tall;
    tilts small; a share of mushrooms grow in touching clusters.

    ``casing="rough"`` lays the caps on a rough casing (``rough``, seeded with the bed's seed):
    each stem's root at the casing height where its axis meets it, the axis drawn about the
    vertical as on a flat bed (stems grow upright whatever the casing's slope: fungal stipes are
    negatively gravitropic, Moore 1991, New Phytol. 117:3-23), every cap and stem shape clear of
    the casing by CAP_CLEARANCE_M. A share ``sunk_share`` of the harvest-size caps grow *partly
    sunk*: placed where the casing beside them (``sink_depth_m``) can rise ``sink_depth_ratio``
    times the cap height above the cap's underside, on a visible stem cut short to make it so
    (at least MIN_SUNK_STEM_M); after SUNK_ATTEMPTS placements without such a spot it grows as an
    ordinary cap. ``pins`` more mushrooms are pins and small buttons: caps of ``pin_cap_diameter_m``
    (log-uniform: more pins than buttons), rounder (``pin_cap_height_ratio``), the harvest stems'
    diameter ratio, stems ``pin_stem_height_ratio`` times the cap diameter, placed after the
    harvest-size caps by the same spacing rules, from their own stream of the seed, except that a
    pin set beside another cap keeps ``pin_touch_gap_m`` from it: PyBullet's convex caps collide
    about 1.3 mm wider than their nominal shape, so at the harvest caps' 0.3-1.5 mm two caps start
    interpenetrated, and the push apart tears out a pin's root (a 9 mm pin's root yields under
    about 2 mN at its cap) before anything has touched it."""

    size: tuple[float, float] = (0.30, 0.30)
    cap_diameter_m: tuple[float, float] = (0.035, 0.055)
    cap_height_ratio: tuple[float, float] = (0.38, 0.48)     # cap height / cap diameter
    stem_diameter_ratio: tuple[float, float] = (0.30, 0.38)  # stem diameter / cap diameter
    stem_diameter_m: tuple[float, float] = (0.010, 0.020)    # and clipped to this
    stem_height_m: tuple[float, float] = (0.025, 0.045)
    tilt_sigma_deg: float = 3.0
    max_tilt_deg: float = 8.0
    cluster_probability: float = 0.4
    touch_gap_m: tuple[float, float] = (0.0003, 0.0015)       # gap between touching caps
    free_gap_m: float = 0.004                                 # min gap between non-cluster caps
    margin_m: float = 0.02                                    # keep caps this far inside the bed
    casing: str = "flat"                                      # "flat" or "rough"
    pins: int = 0                                             # pins and small buttons besides the n
    rough: Casing = ROUGH_CASING
    sunk_share: float = 0.3
    sink_depth_ratio: tuple[float, float] = (0.2, 0.4)        # sink depth / cap height
    pin_cap_diameter_m: tuple[float, float] = (0.005, 0.030)
    pin_cap_height_ratio: tuple[float, float] = (0.45, 0.58)
    pin_stem_height_ratio: tuple[float, float] = (0.5, 1.0)   # stem height / cap diameter
    pin_stem_diameter_m: tuple[float, float] = (0.0015, 0.012)
    pin_touch_gap_m: tuple[float, float] = (0.002, 0.004)     # gap between a clustered pin and its neighbour

    def generate(self, n: int, seed: int) -> Scene:
        if n < 0:
            raise ConfigError(f"--n = {n}: must be >= 0")
        if self.pins < 0:
            raise ConfigError(f"--pins = {self.pins}: must be >= 0")
        if self.casing not in ("flat", "rough"):
            raise ConfigError(f"--casing = {self.casing!r}: must be one of flat, rough")
        casing = FLAT if self.casing == "flat" else replace(self.rough, kind="rough", seed=seed)
        bed = Bed(size=self.size, casing=casing)
        rng = np.random.default_rng(seed)
        placed: list[MushroomSpec] = []
        for i in range(n):
            sunk = not casing.is_flat and rng.random() < self.sunk_share
            self._place(i, rng, placed, bed, pin=False, sunk=sunk)
        pin_rng = np.random.default_rng([_PIN_STREAM, seed])
        for i in range(n, n + self.pins):
            self._place(i, pin_rng, placed, bed, pin=True, sunk=False)
        return Scene(bed, tuple(placed))

    def _place(self, i: int, rng: np.random.Generator, placed: list[MushroomSpec], bed: Bed, pin: bool,
               sunk: bool) -> None:
        for attempt in range(2000):
            spec = self._sample(i, rng, placed, bed, pin, sunk and attempt < SUNK_ATTEMPTS)
            if spec is not None:
                placed.append(spec)
                return
        what = f"{i + 1} mushrooms" if not self.pins else f"mushroom {i} (with {self.pins} pins)"
        raise ConfigError(f"cannot fit {what} on a {self.size[0]} x {self.size[1]} m bed "
                          f"(placed {len(placed)}); use a larger bed or fewer mushrooms")

    def _sizes(self, rng: np.random.Generator, pin: bool) -> tuple[float, float, float, float]:
        """Cap diameter and height, stem diameter and height of one mushroom (m)."""
        if not pin:
            cap_d = rng.uniform(*self.cap_diameter_m)
            cap_h = cap_d * rng.uniform(*self.cap_height_ratio)
            stem_d = float(np.clip(cap_d * rng.uniform(*self.stem_diameter_ratio), *self.stem_diameter_m))
            return cap_d, cap_h, stem_d, rng.uniform(*self.stem_height_m)
        cap_d = math.exp(rng.uniform(*np.log(self.pin_cap_diameter_m)))
        cap_h = cap_d * rng.uniform(*self.pin_cap_height_ratio)
        stem_d = float(np.clip(cap_d * rng.uniform(*self.stem_diameter_ratio), *self.pin_stem_diameter_m))
        return cap_d, cap_h, stem_d, cap_d * rng.uniform(*self.pin_stem_height_ratio)

    def _sample(self, i: int, rng: np.random.Generator, placed: list[MushroomSpec], bed: Bed, pin: bool = False,
                sunk: bool = False) -> MushroomSpec | None:
        cap_d, cap_h, stem_d, stem_h = self._sizes(rng, pin)
        tilt = math.radians(min(abs(rng.normal(0.0, self.tilt_sigma_deg)), self.max_tilt_deg))
        tilt_dir = rng.uniform(0, 2 * math.pi)
        yaw = rng.uniform(0, 2 * math.pi)
        rot = Rotation.from_rotvec([math.cos(tilt_dir) * tilt, math.sin(tilt_dir) * tilt, 0.0]) * \
            Rotation.from_rotvec([0.0, 0.0, yaw])
        axis = rot.apply([0.0, 0.0, 1.0])
        cap_xy_offset = axis[:2] * stem_h  # cap centre relative to the root, in xy
        radius = _footprint_radius(cap_d, cap_h, tilt)
        if placed and rng.random() < self.cluster_probability:
            other = placed[rng.integers(len(placed))]
            touch = self.pin_touch_gap_m if pin else self.touch_gap_m
            gap = rng.uniform(*touch)
            phi = rng.uniform(0, 2 * math.pi)
            centre = other.cap_base_centre[:2] + (_footprint(other) + radius + gap) * \
                np.array([math.cos(phi), math.sin(phi)])
            min_gap = touch[0]
        else:
            half = np.array(self.size) / 2.0 - self.margin_m - radius
            if np.any(half <= 0):
                return None
            centre = rng.uniform(-half, half)
            min_gap = self.free_gap_m
        half = np.array(self.size) / 2.0 - self.margin_m - radius
        if np.any(np.abs(centre) > half):
            return None
        for other in placed:
            dist = float(np.linalg.norm(other.cap_base_centre[:2] - centre))
            if dist < _footprint(other) + radius + min_gap:
                return None
        sink = cap_h * rng.uniform(*self.sink_depth_ratio) if sunk else None
        root = np.array([centre[0] - cap_xy_offset[0], centre[1] - cap_xy_offset[1], 0.0])
        spec = MushroomSpec(id=i, position=tuple(float(v) for v in root),
                            orientation=tuple(float(v) for v in rot.as_quat()),
                            cap_diameter=round(float(cap_d), 5), cap_height=round(float(cap_h), 5),
                            stem_diameter=round(float(stem_d), 5), stem_height=round(float(stem_h), 5))
        return spec if bed.casing.is_flat else self._on_casing(spec, centre, bed, sink)

    def _on_casing(self, spec: MushroomSpec, centre: np.ndarray, bed: Bed, sink_m: float | None
                   ) -> MushroomSpec | None:
        """``spec`` stood on the rough casing with its cap's centre over ``centre`` (xy): the root
        moved onto the surface, for a partly sunk cap the stem cut to sink it ``sink_m`` (Newton
        steps: lengthening the stem by ``ds`` lifts the underside by ``ds axis_z``); None where
        the cap or stem shape would not clear the casing, or the sink cannot be had."""
        axis = spec.axis

        def standing(stem_h: float) -> MushroomSpec:
            x, y = centre - axis[:2] * stem_h
            return replace(spec, position=(float(x), float(y), float(bed.height_at(x, y))),
                           stem_height=round(float(stem_h), 5))

        out = standing(spec.stem_height)
        if sink_m is not None:
            stem_h = spec.stem_height
            for _ in range(4):
                stem_h += (_casing_above_underside(bed, out) - sink_m) / axis[2]
                if not MIN_SUNK_STEM_M <= stem_h <= self.stem_height_m[1]:
                    return None
                out = standing(stem_h)
            if abs(_casing_above_underside(bed, out) - sink_m) > 2e-4:
                return None
        if cap_clearance_m(bed, out) < CAP_CLEARANCE_M:
            return None
        if stem_contact_gap_m(bed, out, 0.0) > 0.8 * out.stem_height:
            return None
        return out


def generate_bed(n: int, seed: int, **kwargs: Any) -> Scene:
    """A seeded realistic bed of ``n`` harvest-size mushrooms (see BedGenerator: e.g.
    ``casing="rough"``, ``pins=K`` more pins and small buttons)."""
    return BedGenerator(**kwargs).generate(n, seed)


def with_material(scene: Scene, mushroom_id: int, **material: float) -> Scene:
    """A copy of the scene where one mushroom carries extra material overrides."""
    spec = scene.by_id(mushroom_id)
    new = replace(spec, material={**spec.material, **material})
    return Scene(scene.bed, tuple(new if m.id == mushroom_id else m for m in scene.mushrooms))
