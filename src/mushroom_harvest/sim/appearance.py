"""How a simulated bed looks to a colour camera: casing and caps whose colours vary as real ones do.

An RGB-D camera sees white caps on dark casing, the strongest cue a real scan offers; so that
perception is tested on that cue and does not assume it, no two beds look alike:

Casing
    Moist peat-based casing is dark brown. Per bed, in HSV: hue ``U(18, 34)`` deg, saturation
    ``U(0.30, 0.60)``, value ``U(0.18, 0.40)``. Over the bed the value varies: each clump of a
    rough casing (``casing.py``) by a factor ``U(0.8, 1.3)`` of its own (a lump dries lighter or
    stays wet), blended in by the clump's Gaussian; a mottle of +-``MOTTLE`` (a random-phase sum of
    waves of 2-6 cm, as the furrows); a speckle of +-``SPECKLE`` per 1.5 mm texel (the grains of
    peat and lime).
Caps and stems
    Fresh button caps are white to cream and brown as they age or bruise (whiteness is how they
    are graded: Hunter L of about 80 to over 93, Gormley 1975, J. Sci. Food Agric. 26:401-411).
    Per mushroom: hue ``U(28, 45)`` deg, saturation ``U(0.03, 0.25)``, value ``U(0.78, 0.96)``;
    its stem a little whiter (0.6 of the cap's saturation, value +0.03).

Everything is drawn from ``seed``; ``bed_seed(scene)`` (the default of ``BedSim``) is a digest of
the bed file's content, so a bed looks the same in every run and two beds differ. A flat casing is
one colour (the box has no texture coordinates over its top); a rough one is textured: PyBullet
maps a height field's texture with columns along -x and rows along +y over the modelled area
(measured: a gradient texture rendered from above and back-projected).
"""

from __future__ import annotations

import colorsys
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..casing import _terms
from ..scene import Scene

CASING_HSV = ((18.0, 34.0), (0.30, 0.60), (0.18, 0.40))     # hue (deg), saturation, value
CLUMP_VALUE = (0.8, 1.3)
MOTTLE = 0.10
MOTTLE_WAVELENGTH_M = (0.02, 0.06)
SPECKLE = 0.06
TEXEL_M = 0.0015
CAP_HSV = ((28.0, 45.0), (0.03, 0.25), (0.78, 0.96))
_STREAM = 0xC010


def bed_seed(scene: Scene) -> int:
    """A seed from the bed file's content (SHA-256 of its JSON): the same bed, the same looks."""
    text = json.dumps(scene.to_dict(), sort_keys=True)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def _rgb(h_deg: float, s: float, v: float) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(h_deg / 360.0, s, v)


@dataclass(frozen=True)
class Appearance:
    """The drawn colours: the casing's base (RGB in [0, 1]) and, for a rough casing, its texture
    (H x W x 3 uint8 over the modelled area, rows along +y, columns along -x); per mushroom id,
    its cap's and stem's RGB."""

    casing_rgb: tuple[float, float, float]
    texture: np.ndarray | None
    cap_rgb: dict[int, tuple[float, float, float]]
    stem_rgb: dict[int, tuple[float, float, float]]

    def texture_file(self, folder: str | None = None) -> Path | None:
        """The texture as a PNG (PyBullet loads textures from files), in a fresh temporary file."""
        if self.texture is None:
            return None
        from PIL import Image

        fd, name = tempfile.mkstemp(suffix=".png", prefix="casing_", dir=folder)
        os.close(fd)
        Image.fromarray(self.texture).save(name)
        return Path(name)


def draw_appearance(scene: Scene, seed: int) -> Appearance:
    """The bed's colours (module docstring), drawn from ``seed``."""
    rng = np.random.default_rng([_STREAM, seed])
    hue, sat, val = (rng.uniform(*r) for r in CASING_HSV)
    base = _rgb(hue, sat, val)
    texture = None
    bed = scene.bed
    if not bed.casing.is_flat:
        texture = _casing_texture(scene, base, rng)
    cap_rgb, stem_rgb = {}, {}
    for m in scene.mushrooms:
        h, s, v = (rng.uniform(*r) for r in CAP_HSV)
        cap_rgb[m.id] = _rgb(h, s, v)
        stem_rgb[m.id] = _rgb(h, 0.6 * s, min(v + 0.03, 1.0))
    return Appearance(base, texture, cap_rgb, stem_rgb)


def _casing_texture(scene: Scene, base: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """The casing's texture over the modelled area: the base colour scaled in value by the
    clumps' factors, the mottle and the speckle."""
    surface = scene.bed.surface
    hx, hy = surface.half_extent_m
    nx, ny = (math.ceil(2.0 * h / TEXEL_M) + 1 for h in (hx, hy))
    x = np.linspace(hx, -hx, nx)            # columns run along -x
    y = np.linspace(-hy, hy, ny)            # rows along +y
    X, Y = np.meshgrid(x, y)
    scale = np.ones(X.shape)
    if surface.casing.kind == "rough":      # a measured (grid) casing has no drawn clumps
        t = _terms(surface.casing, surface.size)
        for cx, cy in t.centre:
            bump = np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2.0 * t.sigma**2))
            scale *= 1.0 + (rng.uniform(*CLUMP_VALUE) - 1.0) * bump
    n = 8
    theta = rng.uniform(0.0, math.pi, n)
    k = 2.0 * math.pi / rng.uniform(*MOTTLE_WAVELENGTH_M, n)
    phase = rng.uniform(0.0, 2.0 * math.pi, n)
    mottle = sum(np.cos(k[i] * (X * math.cos(theta[i]) + Y * math.sin(theta[i])) + phase[i]) for i in range(n)) / n
    scale *= 1.0 + MOTTLE * mottle / max(float(np.abs(mottle).max()), 1e-9)
    scale *= 1.0 + rng.uniform(-SPECKLE, SPECKLE, X.shape)
    rgb = np.clip(np.asarray(base)[None, None, :] * scale[..., None], 0.0, 1.0)
    return np.rint(255.0 * rgb).astype(np.uint8)
