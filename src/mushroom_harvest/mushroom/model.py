"""The mushroom root model, free of any physics engine (paper section III-A, eq. 1-3).

The root is a short elastic rod of diameter ``d`` (the stem's) and length ``L``. Its section:
``A = pi d^2 / 4``, ``I = pi d^4 / 64``, ``J = pi d^4 / 32``, ``c = d / 2``; ``G = E / (2 (1 + nu))``.

Stiffness (eq. 1)
    K_pull = E A / L                         axial, N/m
    K_rot  = G J / L                         torsion, N m/rad
    K_bend = anisotropy * G A L              bending, N m/rad

Our reading of the bending term. Eq. 1 prints ``K_bend = G A / L * L^2`` and the text calls it a
*transversal* stiffness "given the relatively short length of the stem": the shear stiffness of a
short rod, ``k_shear = G A / L`` (N/m), acting on the tip's sideways displacement ``L theta``
through the lever ``L``. As a rotational stiffness about the root that is
``M / theta = (G A / L) L^2 = G A L`` (N m/rad). That exceeds Euler-Bernoulli's ``E I / L`` by
``16 L^2 / (2 (1 + nu) d^2)``, ~6x when the rod is as long as the stem is thick. The paper then
softens bending to 1/5 (``bend_anisotropy``; McGarry & Burton 1994: the stipe is ~5x stiffer
along its axis than across).

Stress at the root from the elastic wrench (axial force N, tension positive; bending moment M_b;
torque T)
    sigma_x  = N / A + |M_b| c / I           the most-tensioned fibre
    tau      = T c / J
    sigma_VM = sqrt(max(sigma_x, 0)^2 + 3 tau^2)          (eq. 2)
    failure when sigma_VM > S_y                            (eq. 3)

Compression does not uproot a mushroom (it pushes the stem into the casing), so only the tensile
side of the root counts: the fibre stress is clipped at zero before entering eq. 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import MushroomConfig


@dataclass(frozen=True)
class RootSection:
    """Cross-section properties of the root rod (SI units)."""

    diameter_m: float

    @property
    def area_m2(self) -> float:
        return math.pi * self.diameter_m**2 / 4.0

    @property
    def second_moment_m4(self) -> float:
        """I = pi d^4 / 64."""
        return math.pi * self.diameter_m**4 / 64.0

    @property
    def polar_moment_m4(self) -> float:
        """J = pi d^4 / 32."""
        return math.pi * self.diameter_m**4 / 32.0

    @property
    def fibre_m(self) -> float:
        """c = d / 2, the distance of the outermost fibre from the axis."""
        return self.diameter_m / 2.0


@dataclass(frozen=True)
class RootStiffness:
    """Stiffness of the three root modes (eq. 1, bending with the anisotropy factor)."""

    pull_N_m: float
    bend_Nm_rad: float
    rot_Nm_rad: float


def shear_modulus(young_Pa: float, poisson: float) -> float:
    """G = E / (2 (1 + nu))."""
    return young_Pa / (2.0 * (1.0 + poisson))


def root_stiffness(stem_diameter_m: float, mat: MushroomConfig) -> RootStiffness:
    """Eq. 1 with our reading of the bending term (module docstring)."""
    sec = RootSection(stem_diameter_m)
    E, L = mat.young_modulus_Pa, mat.root_length_m
    G = shear_modulus(E, mat.poisson_ratio)
    return RootStiffness(
        pull_N_m=E * sec.area_m2 / L,
        bend_Nm_rad=mat.bend_anisotropy * G * sec.area_m2 * L,
        rot_Nm_rad=G * sec.polar_moment_m4 / L,
    )


@dataclass(frozen=True)
class RootStress:
    """Stress components at the root, each as the issue's plan.json reports it (Pa)."""

    axial_Pa: float      # N / A (signed, tension positive)
    bending_Pa: float    # |M_b| c / I
    torsion_Pa: float    # sqrt(3) |T| c / J, the torsion's share of eq. 2
    von_mises_Pa: float  # eq. 2 on the tensile fibre

    def as_dict(self) -> dict[str, float]:
        return {"axial_Pa": self.axial_Pa, "bending_Pa": self.bending_Pa, "torsion_Pa": self.torsion_Pa}


def root_stress(axial_N: np.ndarray | float, bending_Nm: np.ndarray | float, torque_Nm: np.ndarray | float,
                stem_diameter_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised stresses (axial, bending, torsion share, Von Mises) from the root wrench (eq. 2)."""
    sec = RootSection(stem_diameter_m)
    axial = np.asarray(axial_N, dtype=float) / sec.area_m2
    bending = np.abs(np.asarray(bending_Nm, dtype=float)) * sec.fibre_m / sec.second_moment_m4
    tau = np.abs(np.asarray(torque_Nm, dtype=float)) * sec.fibre_m / sec.polar_moment_m4
    sigma_x = np.maximum(axial + bending, 0.0)
    von_mises = np.sqrt(sigma_x**2 + 3.0 * tau**2)
    return axial, bending, math.sqrt(3.0) * tau, von_mises


def stress_of(axial_N: float, bending_Nm: float, torque_Nm: float, stem_diameter_m: float) -> RootStress:
    a, b, t, vm = root_stress(axial_N, bending_Nm, torque_Nm, stem_diameter_m)
    return RootStress(float(a), float(b), float(t), float(vm))


def fails(von_mises_Pa: float | np.ndarray, yield_stress_Pa: float) -> bool | np.ndarray:
    """Eq. 3: the root fails when sigma_VM > S_y."""
    return np.asarray(von_mises_Pa) > yield_stress_Pa


def pull_failure_force_N(stem_diameter_m: float, mat: MushroomConfig) -> float:
    """Net axial pull on the root that fails it: S_y A."""
    return mat.yield_stress_Pa * RootSection(stem_diameter_m).area_m2


def side_failure_force_N(stem_diameter_m: float, lever_m: float, mat: MushroomConfig) -> float:
    """Side force at height ``lever_m`` above the root that fails it: S_y I / (h c)."""
    sec = RootSection(stem_diameter_m)
    return mat.yield_stress_Pa * sec.second_moment_m4 / (lever_m * sec.fibre_m)


def twist_failure_torque_Nm(stem_diameter_m: float, mat: MushroomConfig) -> float:
    """Torque that fails the root: sqrt(3) T c / J = S_y."""
    sec = RootSection(stem_diameter_m)
    return mat.yield_stress_Pa * sec.polar_moment_m4 / (math.sqrt(3.0) * sec.fibre_m)


def classify_motion(axial_Pa: float, bending_Pa: float, torsion_Pa: float, ratio: float = 2.0) -> str:
    """Name the failure mode by the dominant stress: a term at least ``ratio`` times each other
    term names the motion ("pull", "bend", "twist"); otherwise "mixed"."""
    terms = {"pull": max(axial_Pa, 0.0), "bend": bending_Pa, "twist": torsion_Pa}
    name, top = max(terms.items(), key=lambda kv: kv[1])
    others = [v for k, v in terms.items() if k != name]
    return name if all(top >= ratio * v for v in others) else "mixed"
