"""The mushroom bed as data: the bed file format, its validation, and a seeded bed generator.

Bed file (YAML or JSON), the contract later stages and users' own tools rely on::

    bed: {size: [0.30, 0.30], casing_height: 0.0}   # m; the casing surface is z = casing_height
    mushrooms:
      - id: 0
        position: [0.02, -0.01, 0.0]   # m, world: where the stem axis meets the casing surface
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
        out.update(self.material)
        return out


@dataclass(frozen=True)
class Bed:
    size: tuple[float, float] = (0.30, 0.30)
    casing_height: float = 0.0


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
        return {"bed": {"size": list(self.bed.size), "casing_height": self.bed.casing_height},
                "mushrooms": [m.to_dict() for m in self.mushrooms]}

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
_MUSHROOM_KEYS = ("id", "position", "orientation", *_SIZE_RANGES, "mass", *MATERIAL_KEYS)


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
    quat = tuple(q / norm for q in quat)
    sizes = {k: _positive(f"{where}.{k}", data[k], lo, hi) for k, (lo, hi) in _SIZE_RANGES.items()}
    if sizes["cap_height"] > MAX_CAP_HEIGHT_RATIO * sizes["cap_diameter"] + 1e-12:
        raise ConfigError(f"{where}.cap_height = {sizes['cap_height']}: must be <= {MAX_CAP_HEIGHT_RATIO} * "
                          f"cap_diameter = {MAX_CAP_HEIGHT_RATIO * sizes['cap_diameter']:.4g} (a dome on its margin)")
    if sizes["stem_diameter"] >= sizes["cap_diameter"]:
        raise ConfigError(f"{where}.stem_diameter = {sizes['stem_diameter']}: must be < cap_diameter "
                          f"= {sizes['cap_diameter']}")
    mass = None if data.get("mass") is None else _positive(f"{where}.mass", data["mass"], 0.0, 5.0)
    material = {k: data[k] for k in MATERIAL_KEYS if k in data}
    spec = MushroomSpec(id=mid, position=pos, orientation=quat, mass=mass, material=material, **sizes)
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
        if key not in ("size", "casing_height"):
            raise ConfigError(f"{where}: bed.{key}: unknown key (allowed: size, casing_height)")
    size = _vector(f"{where}: bed.size", bed_data.get("size", [0.3, 0.3]), 2)
    for s in size:
        if s <= 0 or s > 10:
            raise ConfigError(f"{where}: bed.size = {list(size)}: each side must be 0 < x <= 10 (m)")
    casing = bed_data.get("casing_height", 0.0)
    casing = check_value(f"{where}: bed.casing_height", casing, float, {"lo": -10.0, "hi": 10.0})
    items = data.get("mushrooms", [])
    if not isinstance(items, list):
        raise ConfigError(f"{where}: mushrooms: expected a list, got {type(items).__name__}")
    mushrooms = tuple(parse_mushroom(m, f"{where}: mushrooms[{i}]") for i, m in enumerate(items))
    ids = [m.id for m in mushrooms]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ConfigError(f"{where}: mushrooms: duplicate id(s) {dup}")
    return Scene(Bed(size=size, casing_height=casing), mushrooms)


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


@dataclass(frozen=True)
class BedGenerator:
    """Realistic harvest-size beds. Harvest sizes: caps 35-55 mm, stems
    10-20 mm thick and 25-45 mm tall; tilts small; a share of mushrooms grow in touching clusters."""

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

    def generate(self, n: int, seed: int) -> Scene:
        if n < 0:
            raise ConfigError(f"--n = {n}: must be >= 0")
        rng = np.random.default_rng(seed)
        placed: list[MushroomSpec] = []
        for i in range(n):
            for _attempt in range(2000):
                spec = self._sample(i, rng, placed)
                if spec is not None:
                    placed.append(spec)
                    break
            else:
                raise ConfigError(f"cannot fit {n} mushrooms on a {self.size[0]} x {self.size[1]} m bed "
                                  f"(placed {len(placed)}); use a larger bed or fewer mushrooms")
        return Scene(Bed(size=self.size), tuple(placed))

    def _sample(self, i: int, rng: np.random.Generator, placed: list[MushroomSpec]) -> MushroomSpec | None:
        cap_d = rng.uniform(*self.cap_diameter_m)
        cap_h = cap_d * rng.uniform(*self.cap_height_ratio)
        stem_d = float(np.clip(cap_d * rng.uniform(*self.stem_diameter_ratio), *self.stem_diameter_m))
        stem_h = rng.uniform(*self.stem_height_m)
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
            gap = rng.uniform(*self.touch_gap_m)
            phi = rng.uniform(0, 2 * math.pi)
            centre = other.cap_base_centre[:2] + (_footprint(other) + radius + gap) * \
                np.array([math.cos(phi), math.sin(phi)])
            min_gap = self.touch_gap_m[0]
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
        root = np.array([centre[0] - cap_xy_offset[0], centre[1] - cap_xy_offset[1], 0.0])
        return MushroomSpec(id=i, position=tuple(float(v) for v in root),
                            orientation=tuple(float(v) for v in rot.as_quat()),
                            cap_diameter=round(float(cap_d), 5), cap_height=round(float(cap_h), 5),
                            stem_diameter=round(float(stem_d), 5), stem_height=round(float(stem_h), 5))


def generate_bed(n: int, seed: int, **kwargs: Any) -> Scene:
    """A seeded realistic bed of ``n`` mushrooms (see BedGenerator)."""
    return BedGenerator(**kwargs).generate(n, seed)


def with_material(scene: Scene, mushroom_id: int, **material: float) -> Scene:
    """A copy of the scene where one mushroom carries extra material overrides."""
    spec = scene.by_id(mushroom_id)
    new = replace(spec, material={**spec.material, **material})
    return Scene(scene.bed, tuple(new if m.id == mushroom_id else m for m in scene.mushrooms))
