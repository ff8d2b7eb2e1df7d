"""All parameters of the system, with the paper's Tables I-IV as defaults.

Every physical value is in SI units and its name says the unit where a reader could doubt.
A configuration is a tree of frozen dataclasses; each field carries a one-line meaning and the
range it must lie in (``_field``). ``Config.from_dict`` rejects unknown keys, wrong types and
out-of-range values (zero, negative, NaN where those make no sense) with a single
``ConfigError`` line that names the key, the value and the allowed range.

YAML layout (every key optional, the defaults fill the rest)::

    mushroom: {young_modulus_Pa: 1.0e5, yield_stress_Pa: 8.0e3, ...}
    gripper:  {max_opening_m: 0.08, ...}
    sim:      {physics_dt_s: 0.001, control_dt_s: 0.01, ...}
    cost:     {w_dist: 8.0, w_goal: 12.0, w_force: 5.0, w_stress: 1.0e-4, ...}
    mppi:     {samples: 60, horizon: 20, ...}

Run ``mushroom-harvest config show`` to print every key with its meaning.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, get_type_hints

import yaml


class ConfigError(ValueError):
    """A configuration or data file is malformed; the message is one line meant for a user."""


def _field(default: Any, doc: str, lo: float | None = None, hi: float | None = None,
           lo_open: bool = True, choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with its meaning and allowed range (``lo < x <= hi`` by default)."""
    return field(default=default, metadata={"doc": doc, "lo": lo, "hi": hi,
                                            "lo_open": lo_open, "choices": choices})


#: The public name for declaring a parameter in another stage's configuration section.
param = _field


def _range_text(meta: dict[str, Any]) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "" if lo is None else f"{lo} {'<' if meta.get('lo_open', True) else '<='} "
    right = "" if hi is None else f" <= {hi}"
    return f"{left}x{right}" if (lo is not None or hi is not None) else "any value"


class Sectioned:
    """A configuration made of named sections (``SECTIONS``: name -> dataclass): validated
    construction from a mapping and validated copies, written once for ``Config`` and its
    ``perception`` section. ``check`` holds the cross-field rules a single range cannot say."""

    SECTIONS: ClassVar[dict[str, type]] = {}
    WHERE: ClassVar[str] = "config"

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, where: str | None = None) -> Any:
        """Build a validated configuration; raise ConfigError (one line) on the first problem."""
        where = cls.WHERE if where is None else where
        out = cls(**build_sections(cls.SECTIONS, data, where))
        out.check(where)
        return out

    def replace(self, **sections: dict[str, Any]) -> Any:
        """A validated copy with some fields changed: ``cfg.replace(mushroom={"cap_lateral_friction": 1})``."""
        return type(self).from_dict(replaced_sections(self, self.SECTIONS, sections, self.WHERE))

    def check(self, where: str) -> None:
        """Cross-field rules (none by default)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class MushroomConfig:
    """Material and contact parameters of a mushroom (paper Table I, eq. 1-3).

    The stiffness values are the *simulation* values: the paper scales E from the measured
    ~0.5 MPa down to tens of kPa so that a 1 ms physics step stays stable (section III-A);
    ``measured_young_modulus_Pa`` keeps the measured value beside it. The yield stress is not
    scaled: the AB-test friction window ``0.3 f_safe < S_y A + m g < 1.0 f_safe`` pins it in absolute terms.

    Why S_y = 8 kPa, L = 15 mm and E = 100 kPa (README, "Parameters and why"): S_y sits in the
    middle of the window ``0.3 f_safe < S_y A + m g < 1.0 f_safe`` (4-16 kPa for the default
    mushroom), ~1.8x from either edge. L sets how much the root is strained per millimetre the
    cap travels in a pull against a bend: bending over pulling is ``a 4 L^2 / ((1 + nu) h d)``
    (a the anisotropy, h the grip height, d the stem): 1.1 at L = 30 mm, where a planner gains as
    much from a bend as from a pull even when the grip could pull, 0.28 at 15 mm. E L sets the
    bending stiffness, which must keep every harvest-size mushroom standing, ``K_bend > m g h``:
    E L = 1500 N/m gives a worst generated mushroom at 1.4x the bound (the default at 2.9x) and a
    visible tilt at a bending failure (~7 deg); at E L = 900 N/m some mushrooms topple.
    """

    young_modulus_Pa: float = _field(1.0e5, "Young's modulus E of the root used in simulation (Pa)", 0.0, 1e9)
    measured_young_modulus_Pa: float = _field(
        5.0e5, "Young's modulus measured on real mushrooms before kinodynamic scaling (Pa)", 0.0, 1e10)
    poisson_ratio: float = _field(0.3, "Poisson ratio nu; G = E / (2 (1 + nu))", 0.0, 0.5, lo_open=False)
    yield_stress_Pa: float = _field(8.0e3, "Von Mises yield stress S_y of the root (eq. 3) (Pa)", 0.0, 1e9)
    root_length_m: float = _field(
        0.015, "length L of the elastic rod of eq. 1: the root zone at the stem's base (m)", 0.0, 0.5)
    bend_anisotropy: float = _field(
        0.2, "factor on the bending stiffness, K_bend_adj = factor * K_bend (paper: 1/5)", 0.0, 10.0)
    damping_ratio: float = _field(1.0, "damping of each root joint as a fraction of critical", 0.0, 10.0,
                                  lo_open=False)
    density_kg_m3: float = _field(
        800.0, "density used for the mass when a mushroom gives none (kg/m^3)", 0.0, 5000.0)
    cap_contact_stiffness_N_m: float = _field(3000.0, "cap contact stiffness c_k (N/m)", 0.0, 1e8)
    cap_contact_damping_Ns_m: float = _field(30.0, "cap contact damping c_d (N s/m)", 0.0, 1e6)
    cap_restitution: float = _field(0.0, "cap restitution c_r", 0.0, 1.0, lo_open=False)
    cap_lateral_friction: float = _field(0.3, "cap lateral friction c_c (realistic: 0.3)", 0.0, 10.0,
                                         lo_open=False)
    cap_spinning_friction: float = _field(0.001, "cap spinning friction c_sc (m)", 0.0, 1.0,
                                          lo_open=False)


#: The per-mushroom material values a bed file may override (names as in MushroomConfig).
MATERIAL_KEYS: tuple[str, ...] = tuple(f.name for f in fields(MushroomConfig))


@dataclass(frozen=True)
class GripperConfig:
    """The floating parallel-jaw gripper with the Franka hand's geometry."""

    max_opening_m: float = _field(0.08, "distance between the fingers fully open (m)", 0.0, 0.5)
    finger_length_m: float = _field(0.054, "finger length along the approach axis (m)", 0.0, 0.3)
    finger_width_m: float = _field(0.02, "finger width across the closing direction (m)", 0.0, 0.1)
    finger_thickness_m: float = _field(0.008, "finger thickness along the closing direction (m)", 0.0, 0.1)
    finger_mass_kg: float = _field(0.015, "mass of each finger (kg)", 0.0, 5.0)
    hand_mass_kg: float = _field(0.73, "mass of the hand (Franka hand: 0.73 kg) (kg)", 0.0, 50.0)
    finger_friction: float = _field(1.0, "finger pad friction; PyBullet multiplies it with the cap's", 0.0,
                                    10.0, lo_open=False)
    finger_max_force_N: float = _field(
        20.0, "force limit of each finger motor: head-room above f_safe (Franka: 70 N) (N)", 0.0, 500.0)
    finger_speed_m_s: float = _field(0.05, "finger closing speed (m/s)", 0.0, 1.0)
    flange_max_force_N: float = _field(2000.0, "force limit of the flange constraint (N)", 0.0, 1e6)
    mount_max_force_N: float = _field(5000.0, "force limit of the constraint that mounts the hand on an arm (N)",
                                      0.0, 1e6)
    f_safe_N: float = _field(3.0, "safe total grip force on a cap; above it the cap bruises (N)", 0.0, 100.0)


@dataclass(frozen=True)
class SimConfig:
    """PyBullet settings (paper Table IV)."""

    physics_dt_s: float = _field(0.001, "physics engine time step (s)", 0.0, 0.1)
    control_dt_s: float = _field(0.01, "controller sampling time (s)", 0.0, 1.0)
    solver_iterations: int = _field(10, "constraint solver iterations", 0, 1000)
    friction_erp: float = _field(0.02, "error reduction parameter of friction constraints", 0.0, 1.0)
    gravity_m_s2: float = _field(9.81, "magnitude of gravity, pointing along -z (m/s^2)", 0.0, 100.0,
                                 lo_open=False)
    casing_friction: float = _field(0.8, "lateral friction of the casing surface", 0.0, 10.0, lo_open=False)
    stem_contact_gap_m: float = _field(
        0.004, "height above the casing where the stem's collision shape starts, so that the root "
               "joint, not a contact with the casing, carries the mushroom (m)", 0.0, 0.05,
        lo_open=False)


@dataclass(frozen=True)
class CostConfig:
    """Weights of the picking cost (paper eq. 4-7, Table II). A weight of 0 switches a term off."""

    w_dist: float = _field(8.0, "omega_d: gripper-to-cap distance weight (eq. 5)", 0.0, 1e6, lo_open=False)
    w_goal: float = _field(12.0, "omega_Mp: cap-to-goal distance weight (eq. 5)", 0.0, 1e6, lo_open=False)
    w_force: float = _field(
        5.0, "omega_f: weight per newton of total grip force while it is above f_safe (eq. 6 as the "
             "text reads it); Table II's 0.005, which we read per millinewton", 0.0, 1e6, lo_open=False)
    w_grip: float = _field(
        0.0, "weight per newton of total grip force *inside* the safe limit (eq. 6 as printed; 0: off, "
             "the text's reading)", 0.0, 1e6, lo_open=False)
    force_margin: float = _field(
        1.0, "C_force penalises the grip above this share of f_safe (1: f_safe itself, the paper's eq. 6); the "
             "harvesting loop plans with harvest.plan_force_margin instead", 0.0, 1.0)
    force_measure: str = _field(
        "contact_and_command", "what C_force reads: 'contact' (the fingers' measured normal force, the paper's) or "
        "'contact_and_command' (the larger of it and the commanded squeeze: in the master a cap that slips partly "
        "out of the fingers feels less than the command; executed open loop on a cap held firmly, the same "
        "command squeezes it with all of it)",
        choices=("contact", "contact_and_command"))
    w_stress: float = _field(1.0e-4, "omega_sigma: root stress reward weight (eq. 7)", 0.0, 1e6,
                             lo_open=False)
    w_neighbour: float = _field(
        0.0, "weight of the highest neighbour root stress, in units of S_y (not in the paper, off by default: "
             "at 1.0 a 54 mm cap's plan no longer reached its goal in 1.4 s)", 0.0, 1e6, lo_open=False)
    w_neighbour_detach: float = _field(
        5.0, "cost per control step for each neighbour whose root the maneuver has torn (not in the paper; "
             "0 is the paper's cost; only a master with neighbours has any)", 0.0, 1e6, lo_open=False)
    goal_offset_m: float = _field(0.05, "the goal is the cap's start position raised by this (m)", 0.0, 1.0)
    goal_tolerance_m: float = _field(0.005, "the plan ends when the freed cap is this close to the goal (m)",
                                     0.0, 1.0)


@dataclass(frozen=True)
class MppiConfig:
    """MPPI planner settings (paper Table III)."""

    samples: int = _field(60, "number of sampling environments K", 0, 100000)
    horizon: int = _field(20, "planning horizon T (control steps)", 0, 10000)
    sampling: str = _field("halton-spline", "noise sampling method", choices=("halton-spline", "gaussian"))
    sigma_twist: float = _field(0.1, "noise std of each gripper twist component, diag(0.1) (m/s, rad/s)",
                                0.0, 100.0)
    sigma_grip: float = _field(0.05, "noise std of the grip command (the 0.05 of Table III)", 0.0, 100.0)
    discount: float = _field(0.95, "rollout cost discount gamma (Table III's 0.95)", 0.0, 1.0)
    knot_scale: int = _field(2, "control steps per spline knot of the halton-spline noise "
                                "(knots = horizon // knot_scale)", 0, 1000)
    spline_degree: int = _field(3, "B-spline degree of the halton-spline noise (1: mppi_torch's "
                                   "piecewise-linear)", 0, 5, lo_open=False)
    halton_blocks: int = _field(16, "blocks of K Halton samples generated once and cycled, one per update",
                                0, 10000)
    ess_min_fraction: float = _field(0.1, "lower bound of the effective sample size, as a fraction of K",
                                     0.0, 1.0)
    ess_max_fraction: float = _field(0.5, "upper bound of the effective sample size, as a fraction of K",
                                     0.0, 1.0)
    initial_beta: float = _field(1.0, "temperature before the first adaptation (cost units)", 0.0, 1e12)
    max_linear_speed_m_s: float = _field(0.1, "gripper speed bound (gentle Panda picking) (m/s)", 0.0, 2.0)
    max_angular_speed_rad_s: float = _field(1.0, "gripper angular speed bound (rad/s)", 0.0, 10.0)
    max_linear_accel_m_s2: float = _field(1.0, "gripper linear acceleration bound (m/s^2)", 0.0, 100.0)
    max_angular_accel_rad_s2: float = _field(10.0, "gripper angular acceleration bound (rad/s^2)", 0.0, 1000.0)
    initial_grip_N: float = _field(
        0.0, "total grip force the master starts closed with (N); 0: hold the mushroom's weight, "
             "initial_grip_safety x m g / initial_grip_friction (at most f_safe)", 0.0, 100.0, lo_open=False)
    initial_grip_safety: float = _field(2.0, "safety factor on the weight of the start grip", 0.0, 100.0)
    initial_grip_friction: float = _field(
        0.3, "cap friction the start grip assumes (a realistic cap's, the paper's 0.3), whatever the true one is: "
             "the same start for every case", 0.0, 10.0)
    max_grip_N: float = _field(6.0, "upper bound of the planner's grip command: head-room above f_safe (N)",
                               0.0, 100.0)
    samples_after_detach: int = _field(
        30, "samples K once the master's root has failed (0: samples); the search that decides pull or bend keeps "
            "the paper's K, lifting the freed cap to the goal needs fewer", -1, 100000)
    horizon_after_detach: int = _field(
        0, "horizon T once the master's root has failed (0: horizon); at 10 a plan let the grip on a freed cap sag "
           "to 0.8 N and the real cap slid out (a single bed that 20 harvests)", -1, 10000)
    time_limit_s: float = _field(1.4, "length of the planned maneuver in master time (s)", 0.0, 600.0)
    workers: int = _field(0, "rollout worker processes (PyBullet) or threads (MuJoCo); 0 = one per CPU core", -1, 256)
    engine: str = _field("mujoco", "physics engine of the planner's master and rollouts (the real world of the "
                         "harvesting loop is always PyBullet's Panda); MuJoCo's plans are ~14x faster and harvested "
                         "as many on the same beds (README, \"Two engines\")", choices=("pybullet", "mujoco"))
    rollout_physics_dt_s: float = _field(
        0.002, "physics time step of the sampling rollouts (s); the master (the plan) always steps at "
               "sim.physics_dt_s. 0 = the master's step", 0.0, 0.1, lo_open=False)


@dataclass(frozen=True)
class MujocoConfig:
    """Settings of the MuJoCo engine of the planner (``--engine mujoco``; ``mjsim/``)."""

    rollout_physics_dt_s: float = _field(
        0.005, "physics step of MuJoCo's sampling rollouts (s); the master steps at sim.physics_dt_s. 0 = "
               "mppi.rollout_physics_dt_s. 5 ms passes the same fidelity test against the 1 ms master as PyBullet's "
               "2 ms (stresses within 10% of S_y, the cap within 0.5 mm); 10 ms does not", 0.0, 0.1, lo_open=False)
    hold_impedance: float = _field(
        0.0, "impedance of MuJoCo's hard equalities (the casing's hold on each root's base, the hand's weld, the "
             "fingers' rack), solimp dmin = dmax, the rack then on the holds' time constant too; 0: MuJoCo's own "
             "(0.95, the rack at 20 ms), under which a rooted cap held in the fingers turns with the hand where "
             "PyBullet's stays (benchmarks/grip_twist.py); 0.999 matches PyBullet's hold but harvested no more "
             "rough-bed caps (docs/beds.md)", 0.0, 0.9999, lo_open=False)


# ----------------------------------------------------------------------------- perception

@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics of the depth stream; defaults: a RealSense D435 at 848 x 480 (its
    recommended depth mode, ~90 deg horizontal field of view). A D405 is the same model with
    ``baseline_m = 0.018`` (see ``D405``)."""

    width_px: int = _field(848, "image width (px)", 0, 8192)
    height_px: int = _field(480, "image height (px)", 0, 8192)
    fx_px: float = _field(425.0, "focal length along x (px)", 0.0, 1e5)
    fy_px: float = _field(425.0, "focal length along y (px)", 0.0, 1e5)
    cx_px: float = _field(423.5, "principal point x, OpenCV convention: pixel centres at integers (px)",
                          -1e4, 1e4)
    cy_px: float = _field(239.5, "principal point y (px)", -1e4, 1e4)
    near_m: float = _field(0.05, "renderer near clipping plane (m)", 0.0, 10.0)
    far_m: float = _field(2.0, "renderer far clipping plane (m)", 0.0, 100.0)
    min_depth_m: float = _field(0.1, "nearest valid depth; closer pixels read 0 (invalid) (m)", 0.0, 10.0,
                                lo_open=False)
    max_depth_m: float = _field(1.0, "farthest valid depth; farther pixels read 0 (invalid) (m)", 0.0, 100.0)


@dataclass(frozen=True)
class NoiseConfig:
    """Depth noise of an active stereo camera (RealSense D4xx). ``model = "none"`` switches it off.

    Stereo depth error grows with the square of depth: ``sigma_z = z^2 * sigma_d / (f * b)``
    (disparity ``d = f b / z``, so ``dz = z^2 / (f b) dd``), with ``sigma_d`` the sub-pixel disparity
    noise (D4xx: ~0.08 px RMS), ``f`` the focal length in px and ``b`` the stereo baseline.
    """

    model: str = _field("stereo", "noise model", choices=("stereo", "none"))
    baseline_m: float = _field(0.050, "stereo baseline b (D435: 0.050, D405: 0.018) (m)", 0.0, 1.0)
    subpixel_px: float = _field(0.08, "RMS sub-pixel disparity noise sigma_d (px)", 0.0, 10.0, lo_open=False)
    depth_unit_m: float = _field(0.001, "depth quantisation step, the Z16 depth unit; 0: none (m)", 0.0, 0.1,
                                 lo_open=False)
    edge_threshold_m: float = _field(0.008, "depth jump to a neighbour that marks a discontinuity (m)", 0.0, 1.0)
    edge_width_px: int = _field(1, "pixels either side of a discontinuity that may drop out (px)", 0, 20,
                                lo_open=False)
    edge_dropout: float = _field(0.6, "probability that a pixel at a discontinuity reads invalid", 0.0, 1.0,
                                 lo_open=False)
    missing_rate: float = _field(0.01, "probability that any other pixel reads invalid", 0.0, 1.0, lo_open=False)
    color_sigma: float = _field(0.01, "std of the colour image's noise per pixel and channel, 0-1 scale (an 8-bit "
                                      "sensor's read and shot noise: a few counts)", 0.0, 1.0, lo_open=False)


@dataclass(frozen=True)
class ScanConfig:
    """Camera poses on an arc over the bed (VGN: 6 views at 30 deg from vertical) and how well the
    robot knows them."""

    views: int = _field(6, "number of camera poses N", 0, 100)
    radius_m: float = _field(0.45, "distance from the camera to the bed centre (m)", 0.0, 5.0)
    polar_deg: float = _field(30.0, "angle of the viewing direction from vertical (deg)", 0.0, 80.0,
                              lo_open=False)
    arc_deg: float = _field(360.0, "azimuth span of the arc; 360: evenly round the bed (deg)", 0.0, 360.0,
                            lo_open=False)
    target_height_m: float = _field(0.03, "height above the casing the cameras look at (m)", -1.0, 1.0)
    pose_sigma_m: float = _field(0.001, "per-view camera position error, std per axis (m)", 0.0, 0.1,
                                 lo_open=False)
    pose_sigma_deg: float = _field(0.1, "per-view camera orientation error, std per axis (deg)", 0.0, 10.0,
                                   lo_open=False)
    icp: str = _field("point-to-plane", "ICP refinement of the poses before fusion",
                      choices=("point-to-plane", "point-to-point", "off"))
    icp_voxel_m: float = _field(0.003, "voxel size of the clouds ICP registers (m)", 0.0, 0.05)
    icp_max_distance_m: float = _field(0.008, "largest correspondence distance in ICP (m)", 0.0, 0.1)
    icp_iterations: int = _field(40, "ICP iterations per view and pass", 0, 1000)


@dataclass(frozen=True)
class FusionConfig:
    """TSDF integration (Open3D): VGN's grid and a finer one for the point cloud."""

    vgn_size_m: float = _field(0.30, "edge of VGN's cube (m)", 0.0, 2.0)
    vgn_resolution: int = _field(40, "voxels along each edge of VGN's grid", 0, 512)
    vgn_floor_m: float = _field(0.05, "height of the casing above the cube's bottom (VGN: the table at "
                                      "finger depth) (m)", 0.0, 1.0, lo_open=False)
    vgn_trunc_voxels: float = _field(4.0, "truncation distance of VGN's grid in voxels", 0.0, 100.0)
    voxel_m: float = _field(0.0015, "voxel size of the fine TSDF the point cloud comes from (m)", 0.0, 0.05)
    trunc_voxels: float = _field(4.0, "truncation distance of the fine TSDF in voxels", 0.0, 100.0)
    min_views: int = _field(2, "fine-TSDF voxels seen by fewer views give no points (capped at the "
                                 "number of views)", 0, 1000)


@dataclass(frozen=True)
class EstimateConfig:
    """Mushroom pose estimation on the fused cloud (casing plane, instances, cap fits)."""

    plane_threshold_m: float = _field(0.003, "RANSAC inlier distance to the casing plane (m)", 0.0, 0.1)
    min_height_m: float = _field(0.012, "points lower than this above the casing are dropped (m)", 0.0, 0.2,
                                 lo_open=False)
    grid_m: float = _field(0.001, "cell of the height map that splits instances (m)", 0.0, 0.01)
    peak_radius_m: float = _field(0.012, "two cap tops are at least this far apart (m)", 0.0, 0.1)
    peak_prominence_m: float = _field(0.004, "a cap top rises at least this above the saddle to a "
                                             "higher neighbour (m)", 0.0, 0.1, lo_open=False)
    min_cap_diameter_m: float = _field(0.015, "smaller fitted caps are rejected (m)", 0.0, 0.5, lo_open=False)
    max_cap_diameter_m: float = _field(0.09, "larger fitted caps are rejected (m)", 0.0, 0.5)
    min_points: int = _field(60, "a cap needs at least this many points (a 20 mm cap gives ~150 at 1.5 mm)", 0,
                             10**7, lo_open=False)
    fit_max_points: int = _field(1000, "a cap fit uses a seeded subsample of at most this many points", 20, 10**6)
    min_score: float = _field(0.3, "detections below this confidence are dropped", 0.0, 1.0, lo_open=False)
    fit_loss_m: float = _field(0.001, "scale of the robust (Cauchy) loss in the cap fit (m)", 0.0, 0.1)
    tilt_prior_deg: float = _field(10.0, "std of the weak prior on a cap's tilt in its fit; 0: none (deg)", 0.0,
                                   90.0, lo_open=False)
    casing_cell_m: float = _field(0.005, "cell of the local casing surface heights are measured from on a rough "
                                         "bed (perception/ground.py); 0: always the RANSAC plane (m)", 0.0, 0.1,
                                  lo_open=False)
    casing_slope: float = _field(1.0, "steepest casing slope (rise / run) the ground test passes; a cap's edge is "
                                      "steeper (generated casings: 0.5-0.8)", 0.0, 10.0)
    flat_casing_m: float = _field(0.004, "a local casing surface within this of the plane (1st-99th percentile) is "
                                         "the plane: the bed is flat (m)", 0.0, 0.1, lo_open=False)


@dataclass(frozen=True)
class DetectConfig:
    """``mushroom-harvest detect`` on a user's own data: how a cloud is cleaned and the bed found."""

    voxel_m: float = _field(0.0015, "a point cloud is downsampled to one point per voxel of this edge "
                                    "(Open3D voxel_down_sample; the fine TSDF's voxel) (m)", 0.0, 0.05)
    outlier_radius_m: float = _field(0.005, "edge of the cells whose 3 x 3 x 3 block round a point's own is its "
                                            "neighbourhood (at least 2 voxels) (m)", 0.0, 0.1)
    outlier_min_neighbours: int = _field(6, "points with fewer other points in their neighbourhood are "
                                            "outliers; 0: keep all", 0, 1000, lo_open=False)
    casing_cell_m: float = _field(0.015, "cell of the casing height grid heights are measured from (an uneven "
                                        "casing); 0: the RANSAC plane (m)", 0.0, 1.0, lo_open=False)
    casing_band_m: float = _field(0.008, "casing points lie within this of the RANSAC plane (m)", 0.0, 0.1)
    max_height_m: float = _field(0.15, "points farther above the casing are not the bed (m)", 0.0, 2.0)
    margin_m: float = _field(0.01, "fused region of a recording beyond the extent of its casing (m)", 0.0, 1.0,
                             lo_open=False)


PERCEPTION_SECTIONS: dict[str, type] = {"camera": CameraConfig, "noise": NoiseConfig, "scan": ScanConfig,
                              "fusion": FusionConfig, "estimate": EstimateConfig, "detect": DetectConfig}


@dataclass(frozen=True)
class PerceptionConfig(Sectioned):
    """All perception parameters, the ``perception:`` section of ``Config``; YAML layout
    ``perception: {camera: {...}, noise: {...}, scan: {...}, fusion: {...}, estimate: {...}, detect: {...}}``."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    WHERE: ClassVar[str] = "perception"

    def check(self, where: str = "perception") -> None:
        """Cross-field rules a single range cannot say."""
        c = self.camera
        if c.far_m <= c.near_m:
            raise ConfigError(f"{where}: camera.far_m = {c.far_m}: must be > near_m = {c.near_m}")
        if c.max_depth_m <= c.min_depth_m:
            raise ConfigError(f"{where}: camera.max_depth_m = {c.max_depth_m}: must be > min_depth_m = "
                              f"{c.min_depth_m}")
        e = self.estimate
        if e.max_cap_diameter_m <= e.min_cap_diameter_m:
            raise ConfigError(f"{where}: estimate.max_cap_diameter_m = {e.max_cap_diameter_m}: must be > "
                              f"min_cap_diameter_m = {e.min_cap_diameter_m}")


# ----------------------------------------------------------------------------- the loop

@dataclass(frozen=True)
class HarvestConfig:
    """The harvesting loop (Algorithm 1): the "real world" cell, the arm's motions and the loop's rules.

    Two spreads of each material value, kept apart: the one the planner *assumes* (``*_spread``: its
    robust worst cases, ``plan_yield_factor`` and the fragile neighbours are made from them) and the
    one the real world *draws* its true values from (``world_*_spread``). By default they are equal
    (the planner knows how much mushrooms vary); widen the world's to test the loop beyond what the
    planner assumes. A value a bed file gives for a mushroom is its truth and is never redrawn."""

    stiffness_spread: float = _field(0.2, "assumed spread of E: the planner's worst cases span configured E x "
                                          "(1 -+ s)", 0.0, 0.9, lo_open=False)
    yield_spread: float = _field(0.2, "assumed spread of S_y: configured S_y x (1 -+ s)", 0.0, 0.9, lo_open=False)
    friction_spread: float = _field(0.05, "assumed spread of the cap friction: configured value -+ s", 0.0, 1.0,
                                    lo_open=False)
    world_stiffness_spread: float = _field(0.2, "the real world's true E of each mushroom: configured E x "
                                                "U(1 - s, 1 + s)", 0.0, 0.9, lo_open=False)
    world_yield_spread: float = _field(0.2, "the real world's true S_y: configured S_y x U(1 - s, 1 + s)",
                                       0.0, 0.9, lo_open=False)
    world_friction_spread: float = _field(0.05, "the real world's true cap friction: configured value + U(-s, s)",
                                          0.0, 1.0, lo_open=False)
    plan_yield_factor: float = _field(
        1.5, "robust planning: the master's S_y is the configured one times this, so that a plan tears out the "
             "strongest, softest root of the spread: (1 + yield_spread) / (1 - stiffness_spread) = 1.5", 0.0, 10.0)
    plan_force_margin: float = _field(
        0.85, "robust planning: the loop's plans keep the grip under this share of f_safe (the planner's "
             "cost.force_margin; the start grip too): the real world's 1 ms contact transients rise up to "
             "~20% above a steady squeeze, and the judge counts a bruise at any step above f_safe; at 0.8 "
             "the demo's 54 mm cap started at 2.4 N instead of its 2.49 N and slipped out in the lift",
        0.0, 1.0)
    retry_yield_gain: float = _field(
        1.3, "a retry at a mushroom whose root held plans against an S_y this much higher again", 1.0, 10.0,
        lo_open=False)
    arm_base_x_m: float = _field(-0.55, "Panda base position beside the bed, x (bed centre at 0) (m)", -3.0, 3.0)
    arm_base_y_m: float = _field(0.0, "Panda base position, y (m)", -3.0, 3.0)
    arm_base_z_m: float = _field(0.0, "Panda base height (the casing surface is at the bed's casing_height) (m)",
                                 -2.0, 2.0)
    speed_fraction: float = _field(0.9, "free-space moves: fraction of the Panda's joint velocity limits",
                                   0.0, 1.0)
    accel_fraction: float = _field(0.7, "free-space moves: fraction of the Panda's joint acceleration limits",
                                   0.0, 1.0)
    jerk_fraction: float = _field(0.7, "free-space moves: fraction of the Panda's joint jerk limits (7500 rad/s^3)",
                                  0.0, 1.0)
    approach_height_m: float = _field(0.06, "pre-grasp pose: TCP this far above the grasp (m)", 0.0, 0.5)
    cartesian_speed_m_s: float = _field(0.4, "TCP speed of the straight descent and lift (m/s)", 0.0, 1.0)
    cartesian_accel_m_s2: float = _field(5.0, "TCP acceleration of the straight descent and lift (m/s^2)",
                                         0.0, 20.0)
    lift_clear_m: float = _field(0.08, "after the plan, lift the TCP to this height above the casing (m)",
                                 0.0, 0.5)
    drop_x_m: float = _field(-0.25, "drop-off point (a bin beside the bed), x (m)", -3.0, 3.0)
    drop_y_m: float = _field(-0.30, "drop-off point, y (m)", -3.0, 3.0)
    drop_z_m: float = _field(0.20, "TCP height at the drop-off (m)", 0.0, 2.0)
    scan_from: str = _field("drop-off", "where the arm waits while the bed is scanned: drop-off (where it dropped the "
                                        "last mushroom; it parks first only where its model says it would hide the "
                                        "bed from a view) or park (out of view before every scan)",
                            choices=("drop-off", "park"))
    drop_wait_s: float = _field(0.3, "after opening the hand over the bin, wait this long before the arm moves on "
                                     "(s): the mushroom must have left the fingers", 0.0, 10.0, lo_open=False)
    grasp_speed_m_s: float = _field(
        0.02, "the fingers' speed when the arm's hand closes on a cap (m/s), as the robot adapter's grasp command "
              "(robot.franka.controller_stream's gripper_speed_m_s): a finger's momentum at contact adds about "
              "m v / dt to the squeeze for a physics step, 0.75 N per finger at the 0.05 m/s the fingers open at; "
              "that bruised a 52 mm cap started at 2.27 N (3.09 N for 1 ms)", 0.0, 1.0)
    grasp_centring_m_per_N_s: float = _field(
        0.0, "the real world's hand, while it closes on a cap, moves across its closing axis towards the finger "
             "that bears more at this speed per newton of the two fingertip sensors' difference (m/(N s); "
             "robot.world.RealWorld.close_centred): a compliant close that centres the hand on a cap its "
             "perceived centre missed (30 does: README, 'The gripper'). 0, the default: the hand stays where "
             "the plan put it; on rough beds 30 harvested no more ready caps and tore out more pins",
        0.0, 100.0, lo_open=False)
    carry_grip_N: float = _field(
        2.0, "least squeeze on a freed mushroom while the arm lifts and carries it to the bin (N); the plan's "
             "last grip where higher (the transport shakes it more than the plan's slow lift); also in the uproot "
             "once the hand stands higher above its grasp than any root stretches before it fails (twice S_y L / E "
             "of the planned root, 3.6 mm): the plan eases its grip to what holds its master's cap, and the real "
             "fingers lose caps there", 0.0, 100.0,
        lo_open=False)
    after_failure_s: float = _field(
        0.1, "the arm follows the plan this long after its master's root failed, then lifts straight up (s): "
             "past the failure the plan's sampled twists wander and drag the freed cap over the casing, which "
             "the real fingers do not hold through (motion.pick.uproot_end_s); a large value keeps the whole plan",
        0.0, 100.0, lo_open=False)
    rrt_time_s: float = _field(3.0, "time budget of one RRT-Connect query (s)", 0.0, 600.0)
    collision_margin_m: float = _field(0.005, "clearance the free-space motions keep from obstacles (m)", 0.0, 0.1,
                                       lo_open=False)
    finger_casing_clearance_m: float = _field(
        0.001, "at the grasp and on the descent the finger tips keep this from the perceived casing (m): on a rough "
               "casing that stands close under them the hand holds the cap higher up its rim (the flat fingers still "
               "bear on the rim's vertical band), never so high that they would not reach the band. 1 mm: on the three "
               "held-out rough sets 142 of 156 ready caps harvested and 188 of 192 small ones left standing, against "
               "135 and 191 at 2 mm, 0 bruised either way (docs/beds.md, 'How close the fingertips come')", 0.0, 0.05,
        lo_open=False)
    min_cap_diameter_m: float = _field(
        0.032, "a detected cap is ready to pick (detections' ready: true) from this diameter on (m). A grower's rule: "
               "pick a closed cap once it has the smallest size sold and leave the smaller to grow (a button left "
               "doubles in size in about a day); 32 mm lies between the generated pins and small buttons (5-30 mm) and "
               "the harvest-size caps (35-55 mm), 3 mm from each", 0.0, 0.2, lo_open=False)
    max_attempts: int = _field(2, "attempts at one mushroom before it is skipped", 0, 100)
    max_picks: int = _field(40, "attempt limit of the whole loop", 0, 10000)
    disturbed_mm: float = _field(2.0, "a neighbour whose apex moved more than this was disturbed (mm)", 0.0, 100.0)
    detector: str = _field("analytic", "grasp detector", choices=("analytic", "vgn"))
    vgn_weights: str = _field("", "VGN's network for detector vgn: this project's checkpoint or VGN's own weights "
                                  "(e.g. ethz-asl/vgn's vgn_conv.pth, docs/grasping.md); empty: the shipped checkpoint")
    uproot_control: str = _field(
        "open-loop", "open-loop: the arm replays the plan MPPI made in the master; closed-loop: MPPI re-plans every "
                     "control period from a master re-synchronised with the robot's sensing (needs mppi.engine "
                     "mujoco)", choices=("open-loop", "closed-loop"))
    trace_contacts: bool = _field(
        False, "write the judge's per-step trace of each pick's target, its pose and every contact on it (where on "
               "the cap each finger touches, the casing's push), as pick_NN/contacts.npz and contacts.png "
               "(robot/contacts.py; ground truth for a person, never read by the loop)")


_SECTIONS: dict[str, type] = {"mushroom": MushroomConfig, "gripper": GripperConfig, "sim": SimConfig,
                              "cost": CostConfig, "mppi": MppiConfig, "mujoco": MujocoConfig,
                              "perception": PerceptionConfig, "harvest": HarvestConfig}


@dataclass(frozen=True)
class Config(Sectioned):
    """The whole configuration; every section optional in a file."""

    mushroom: MushroomConfig = field(default_factory=MushroomConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    mppi: MppiConfig = field(default_factory=MppiConfig)
    mujoco: MujocoConfig = field(default_factory=MujocoConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    harvest: HarvestConfig = field(default_factory=HarvestConfig)

    def check(self, where: str = "config") -> None:
        ratio = self.sim.control_dt_s / self.sim.physics_dt_s
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError(f"{where}: sim.control_dt_s = {self.sim.control_dt_s}: must be a whole multiple of "
                              f"sim.physics_dt_s = {self.sim.physics_dt_s}")
        for key, roll in (("mppi.rollout_physics_dt_s", self.mppi.rollout_physics_dt_s),
                          ("mujoco.rollout_physics_dt_s", self.mujoco.rollout_physics_dt_s)):
            _check_rollout_step(self, key, roll, where)
        if self.harvest.uproot_control == "closed-loop" and self.mppi.engine != "mujoco":
            raise ConfigError(f"{where}: harvest.uproot_control = closed-loop re-synchronises the master every "
                              f"control period, which only the MuJoCo engine does: set mppi.engine = mujoco "
                              f"(not {self.mppi.engine})")


Config.SECTIONS = _SECTIONS
PerceptionConfig.SECTIONS = PERCEPTION_SECTIONS


def _check_rollout_step(cfg: Config, key: str, roll: float, where: str) -> None:
    """A rollout physics step (0: the default) must be no finer than the master's and divide the control period."""
    if roll <= 0.0:
        return
    if roll < cfg.sim.physics_dt_s - 1e-12:
        raise ConfigError(f"{where}: {key} = {roll}: must be at least sim.physics_dt_s = {cfg.sim.physics_dt_s} "
                          f"(a coarser master step needs this set too, or 0 for the master's step)")
    ratio = cfg.sim.control_dt_s / roll
    if abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(f"{where}: {key} = {roll}: must divide sim.control_dt_s = {cfg.sim.control_dt_s}")


def build_sections(sections: dict[str, type], data: Any, where: str) -> dict[str, Any]:
    """Validate a mapping of named sections (each a dataclass in ``sections``)."""
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of sections, got {type(data).__name__}")
    out = {}
    for name, value in data.items():
        if name not in sections:
            raise ConfigError(f"{where}: unknown section '{name}' (allowed: {', '.join(sections)})")
        cls = sections[name]
        nested = getattr(cls, "from_dict", None)   # a section of sections (perception)
        out[name] = nested(value, where=f"{where}: {name}") if nested else build_section(cls, value, f"{where}: {name}")
    return out


def replaced_sections(obj: Any, sections: dict[str, type], changes: dict[str, dict[str, Any]],
                      where: str) -> dict[str, Any]:
    """``obj`` (a sectioned dataclass) as a dict, with ``changes`` applied section by section."""
    data = dataclasses.asdict(obj)
    for name, values in changes.items():
        if name not in sections:
            raise ConfigError(f"{where}: unknown section '{name}' (allowed: {', '.join(sections)})")
        for key, value in values.items():   # a section of sections merges one level down
            if isinstance(value, dict) and isinstance(data[name].get(key), dict):
                data[name][key].update(value)
            else:
                data[name][key] = value
    return data


def build_section(cls: type, data: Any, where: str, base: Any = None) -> Any:
    """Validate ``data`` (a mapping) against dataclass ``cls``; fields missing take ``base``'s values."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__} {data!r}")
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    values = {} if base is None else dataclasses.asdict(base)
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"{where}.{key}: unknown key (allowed: {', '.join(known)})")
        values[key] = check_value(f"{where}.{key}", value, hints[key], known[key].metadata)
    return cls(**values)


def check_value(key: str, value: Any, typ: Any, meta: dict[str, Any]) -> Any:
    """Coerce and range-check one value; raise ConfigError naming key, value and range."""
    allowed = _range_text(meta)
    if typ is str:
        if not isinstance(value, str) or (meta.get("choices") and value not in meta["choices"]):
            raise ConfigError(f"{key} = {value!r}: must be {allowed}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: must be true or false")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {value!r}: must be a number, {allowed}")
    if typ is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{key} = {value!r}: must be a whole number, {allowed}")
        value = int(value)
    else:
        value = float(value)
    if math.isnan(value) or math.isinf(value):
        raise ConfigError(f"{key} = {value!r}: must be a finite number, {allowed}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open", True) and value == lo)):
        raise ConfigError(f"{key} = {value!r}: out of range, must be {allowed}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key} = {value!r}: out of range, must be {allowed}")
    return value


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads ``1.0e5`` or ``3e4`` (no exponent sign) as strings; read them as floats,
    as YAML 1.2 and every user does."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def read_yaml(path: str | Path) -> Any:
    """Read a YAML or JSON file (JSON is YAML); raise ConfigError with the file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}:{at} not valid YAML/JSON ({problem})") from None


#: ``--set section.key=value`` overrides of the running command (``settings``), applied by
#: ``load_config`` on top of the file (or the defaults), in the order given.
_SETTINGS: list[tuple[str, dict[str, Any]]] = []


def parse_setting(text: str) -> tuple[str, dict[str, Any]]:
    """``section.key=value`` (or ``section.sub.key=value``) as ``(section, {key: value})``; the value
    is read as YAML (``0.3``, ``1e4``, ``mujoco``), then validated as a file's would be."""
    where = f"--set {text}"
    name, sep, raw = text.partition("=")
    parts = name.strip().split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise ConfigError(f"{where}: expected section.key=value (for instance --set mppi.samples=30)")
    try:
        value = yaml.load(raw, Loader=_Loader) if raw.strip() else raw
    except yaml.YAMLError:
        value = raw
    for key in reversed(parts[1:]):
        value = {key: value}
    return parts[0], value


def with_settings(cfg: Config, texts: Sequence[str]) -> Config:
    """``cfg`` with ``--set section.key=value`` overrides applied (a bad one: one ConfigError line)."""
    if not texts:
        return cfg
    try:
        return cfg.replace(**_merged([parse_setting(t) for t in texts]))
    except ConfigError as exc:
        raise ConfigError(f"--set {' --set '.join(texts)}: {str(exc).removeprefix('config: ')}") from None


@contextlib.contextmanager
def settings(texts: Sequence[str]) -> Iterator[None]:
    """Apply ``--set`` overrides to every ``load_config`` inside the block (a command's run)."""
    parsed = [parse_setting(t) for t in texts]
    if parsed:
        try:
            Config().replace(**_merged(parsed))     # a bad key or value fails here, in one line
        except ConfigError as exc:
            raise ConfigError(f"--set {' --set '.join(texts)}: {str(exc).removeprefix('config: ')}") from None
    _SETTINGS.extend(parsed)
    try:
        yield
    finally:
        del _SETTINGS[len(_SETTINGS) - len(parsed):]


def _merge(into: dict[str, Any], change: dict[str, Any]) -> None:
    for key, value in change.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _merged(parsed: Sequence[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Overrides as one change per section, applied together so that a rule across keys sees them all."""
    out: dict[str, Any] = {}
    for section, change in parsed:
        _merge(out.setdefault(section, {}), change)
    return out


def with_active_settings(cfg: Config) -> Config:
    """``cfg`` with the running command's ``--set`` overrides (``settings``) applied on top."""
    return cfg.replace(**_merged(_SETTINGS)) if _SETTINGS else cfg


def active_settings() -> list[tuple[str, dict[str, Any]]]:
    """The running command's ``--set`` overrides (empty outside a ``settings`` block)."""
    return list(_SETTINGS)


def load_config(path: str | Path | None) -> Config:
    """Load a configuration file (``None``: the defaults), then the running command's ``--set``
    overrides (applied together, so that rules across keys see all of them)."""
    cfg = Config() if path is None else Config.from_dict(read_yaml(path), where=str(path))
    return cfg.replace(**_merged(_SETTINGS)) if _SETTINGS else cfg


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def describe() -> str:
    """Every key with its default, range and meaning, for ``mushroom-harvest config show``."""
    lines: list[str] = []

    def section(name: str, cls: type, indent: str) -> None:
        lines.append(f"{indent}{name}:")
        for f in fields(cls):
            if "doc" not in f.metadata:   # a section of sections
                section(f.name, PERCEPTION_SECTIONS[f.name], indent + "  ")
                continue
            if isinstance(f.default, bool):   # YAML's spelling
                lines.append(f"{indent}  {f.name}: {str(f.default).lower():<12} # {f.metadata['doc']} [true or false]")
                continue
            lines.append(f"{indent}  {f.name}: {f.default!r:<12} # {f.metadata['doc']} [{_range_text(f.metadata)}]")

    for name, cls in _SECTIONS.items():
        section(name, cls, "")
    return "\n".join(lines)
