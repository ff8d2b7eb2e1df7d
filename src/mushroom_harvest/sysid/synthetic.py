"""Realistic synthetic stress-strain trials with known truth, for tests and the shipped sample.

The mechanical model (one law for every motion, each in its own stress and strain):

- the root is the rod of ``mushroom/model.py``; its *moduli* per motion are E (pull),
  the bending modulus ``E_b = K_bend L / I`` with eq. 1's ``K_bend = anisotropy * G A L``,
  i.e. ``E_b = 16 anisotropy G L^2 / d^2`` (bend), and G (twist);
- every mode fails at the same Von Mises stress S_y (eq. 2-3): at sigma = S_y in a pull or a
  bend, at tau = S_y / sqrt(3) in a twist;
- the curve, in the normalised strain ``e = modulus * strain / S_mode`` and stress
  ``s = stress / S_mode``, has the three regions of a soft biological tissue: a *toe* while the
  fibres straighten, ``e_t = e - e0 (1 - exp(-e / e0))`` (``e0`` 2-5 %), a *linear* region
  ``s = e_t`` up to the proportional limit ``p`` (60-75 % of the failure stress), and
  *softening* ``s = p + (u - p) tanh((e_t - p) / (u - p))`` (``u`` 1.1-1.3) until ``s = 1``,
  where the root breaks: the load falls within ~2 ms to a residual 0-10 % (the stem still rubs
  the casing) while the hand keeps moving. The slope of the linear region *is* the modulus.
- The picker loads by hand: after 0.2-0.4 s at rest the strain rises for 1.5-2.5 s with a
  speed that wanders by up to +-30 % (``g(s) = s + a sin(2 pi k s) / (2 pi k)``).

Sensors (``Sensors``): both channels sampled together (default 500 Hz, within what a Touchence
Shokac chip and a Phasespace tracker give), each with white Gaussian noise of rms ``noise`` times
the channel's peak, a linear drift reaching ``drift`` times the peak by the end of the trial
(random sign), and a constant offset up to ``offset`` times the peak (the sensor's bias, the
tracker's origin). For scale: at noise 0.01 a 15 mm stem's bending trial, whose side force at
35 mm peaks near 0.08 N, carries 0.8 mN of force noise.

``specimen_cv`` adds biological variation: each specimen's E, G, anisotropy and S_y are drawn
log-normally around the population values (the truth of each specimen is written in its header).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..mushroom.model import RootSection
from .reader import MOTIONS, Trial


@dataclass(frozen=True)
class Material:
    """The truth a synthetic trial is made from (measured, unscaled values; README, "Parameters and why")."""

    young_modulus_Pa: float = 5.0e5
    poisson_ratio: float = 0.3
    bend_anisotropy: float = 0.2
    yield_stress_Pa: float = 8.0e3

    @property
    def shear_modulus_Pa(self) -> float:
        return self.young_modulus_Pa / (2.0 * (1.0 + self.poisson_ratio))

    def bending_modulus_Pa(self, stem_diameter_m: float, root_length_m: float) -> float:
        """E_b = K_bend L / I with K_bend = anisotropy G A L (eq. 1, our reading)."""
        sec = RootSection(stem_diameter_m)
        k_bend = self.bend_anisotropy * self.shear_modulus_Pa * sec.area_m2 * root_length_m
        return k_bend * root_length_m / sec.second_moment_m4


@dataclass(frozen=True)
class Sensors:
    """Sensor model: noise, drift and offset as fractions of each channel's peak."""

    noise: float = 0.01
    drift: float = 0.005
    offset: float = 0.05
    sample_rate_Hz: float = 500.0


@dataclass(frozen=True)
class Specimen:
    """Geometry of one trial's mushroom (m); ``lever_height_m`` only for a bend."""

    stem_diameter_m: float
    root_length_m: float
    lever_height_m: float | None = None


def random_specimen(motion: str, rng: np.random.Generator) -> Specimen:
    """Harvest-size geometry: stems 12-18 mm, root 8-12 mm, a bending hand 30-40 mm up."""
    d = float(rng.uniform(0.012, 0.018))
    L = float(rng.uniform(0.008, 0.012))
    h = float(rng.uniform(0.030, 0.040)) if motion == "bend" else None
    return Specimen(d, L, h)


def _curve(e: np.ndarray, e0: float, p: float, u: float) -> np.ndarray:
    """Normalised stress of the toe-linear-softening law (module docstring)."""
    et = e - e0 * (1.0 - np.exp(-e / e0))
    soft = p + (u - p) * np.tanh((et - p) / (u - p))
    return np.where(et <= p, et, soft)


def _failure_strain(e0: float, p: float, u: float) -> float:
    """Normalised strain e where the law reaches s = 1 (solved on the toe's inverse by bisection)."""
    et_f = p + (u - p) * math.atanh((1.0 - p) / (u - p))
    lo, hi = et_f, et_f + e0  # e_t(e) = e - e0 (1 - exp(-e/e0)) lies in [e - e0, e]
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if mid - e0 * (1.0 - math.exp(-mid / e0)) < et_f:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def mode_constants(motion: str, material: Material, spec: Specimen) -> tuple[float, float]:
    """(modulus, failure stress) of the motion in its own stress measure (Pa)."""
    if motion == "pull":
        return material.young_modulus_Pa, material.yield_stress_Pa
    if motion == "bend":
        return material.bending_modulus_Pa(spec.stem_diameter_m, spec.root_length_m), material.yield_stress_Pa
    return material.shear_modulus_Pa, material.yield_stress_Pa / math.sqrt(3.0)


def synthetic_trial(motion: str, seed: int, material: Material = Material(), sensors: Sensors = Sensors(),
                    specimen: Specimen | None = None, name: str | None = None) -> Trial:
    """One trial of ``motion`` that runs until the root fails; same seed, same trial."""
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}")
    rng = np.random.default_rng(seed)
    spec = specimen or random_specimen(motion, rng)
    sec = RootSection(spec.stem_diameter_m)
    modulus, s_fail = mode_constants(motion, material, spec)

    e0, p, u = rng.uniform(0.02, 0.05), rng.uniform(0.60, 0.75), rng.uniform(1.1, 1.3)
    e_fail = _failure_strain(e0, p, u)
    rest_s, load_s, post_s = rng.uniform(0.2, 0.4), rng.uniform(1.5, 2.5), rng.uniform(0.2, 0.3)
    a, k = rng.uniform(0.0, 0.3), int(rng.integers(1, 3))
    residual, decay_s = rng.uniform(0.0, 0.1), 0.002

    dt = 1.0 / sensors.sample_rate_Hz
    t = np.arange(0.0, rest_s + load_s + post_s, dt)
    s = np.clip((t - rest_s) / load_s, 0.0, None)
    g = np.where(s <= 1.0, s + a * np.sin(2 * np.pi * k * s) / (2 * np.pi * k), 1.0 + (1.0 + a) * (s - 1.0))
    e = e_fail * g  # normalised strain; after failure the hand keeps its last speed
    stress_n = _curve(e, e0, p, u)
    after = s > 1.0
    t_fail = rest_s + load_s
    stress_n[after] = residual + (1.0 - residual) * np.exp(-(t[after] - t_fail) / decay_s)
    stress = stress_n * s_fail                    # Pa, in the mode's own measure
    strain = e * s_fail / modulus

    c = sec.fibre_m
    if motion == "pull":
        load, motion_ch = stress * sec.area_m2, strain * spec.root_length_m
    elif motion == "bend":  # sigma = M c / I, M = F h;  strain = theta c / L
        load = stress * sec.second_moment_m4 / (c * spec.lever_height_m)
        motion_ch = strain * spec.root_length_m / c
    else:                   # tau = T r / J;  gamma = phi r / L
        load, motion_ch = stress * sec.polar_moment_m4 / c, strain * spec.root_length_m / c

    def measured(x: np.ndarray) -> np.ndarray:
        peak = float(np.max(np.abs(x)))
        sign = rng.choice([-1.0, 1.0])
        return (x + sensors.noise * peak * rng.standard_normal(len(x))
                + sign * sensors.drift * peak * t / t[-1]
                + sensors.offset * peak * rng.uniform(-1.0, 1.0))

    header = {
        "synthetic": "yes, made by mushroom_harvest.sysid.synthetic, not a measurement",
        "generator": f"seed {seed}, noise {sensors.noise:g}, drift {sensors.drift:g}, offset {sensors.offset:g}, "
                     f"{sensors.sample_rate_Hz:g} Hz",
        "true_young_modulus_Pa": f"{material.young_modulus_Pa:.6g}",
        "true_shear_modulus_Pa": f"{material.shear_modulus_Pa:.6g}",
        "true_poisson_ratio": f"{material.poisson_ratio:.6g}",
        "true_bend_anisotropy": f"{material.bend_anisotropy:.6g}",
        "true_yield_stress_Pa": f"{material.yield_stress_Pa:.6g}",
    }
    return Trial(source=name or f"synthetic-{motion}-{seed}", motion=motion,
                 stem_diameter_m=spec.stem_diameter_m, root_length_m=spec.root_length_m,
                 lever_height_m=spec.lever_height_m, time_s=t, load=measured(load),
                 displacement=measured(motion_ch), header=header)


def vary(material: Material, cv: float, rng: np.random.Generator) -> Material:
    """A specimen drawn around the population: E, nu-preserving G, anisotropy and S_y log-normal."""
    if cv <= 0.0:
        return material
    f = np.exp(cv * rng.standard_normal(3))
    return replace(material, young_modulus_Pa=material.young_modulus_Pa * f[0],
                   bend_anisotropy=material.bend_anisotropy * f[1], yield_stress_Pa=material.yield_stress_Pa * f[2])


def synthetic_campaign(seed: int, trials_per_motion: int = 3, material: Material = Material(),
                       sensors: Sensors = Sensors(), specimen_cv: float = 0.0) -> list[Trial]:
    """``trials_per_motion`` trials of each motion, each on its own random specimen.

    Trial ``j`` of motion ``m`` uses the seed ``seed * 1000 + 100 * index(m) + j``, so one
    campaign seed fixes every trial."""
    trials = []
    for mi, motion in enumerate(MOTIONS):
        for j in range(trials_per_motion):
            s = seed * 1000 + 100 * mi + j
            mat = vary(material, specimen_cv, np.random.default_rng([s, 7]))
            trials.append(synthetic_trial(motion, s, mat, sensors, name=f"synthetic-{motion}-{s}"))
    return trials
