"""A mushroom as a PyBullet multibody with an elastic, breakable root (paper Fig. 2).

Kinematic chain, all joints at the root point (where the stem axis meets the casing), axes in
the mushroom's local frame (stem axis = +z):

    root body --prismatic z--> l0 --revolute x--> l1 --revolute y--> l2 --revolute z--> stem --fixed--> cap

The prismatic joint is the axial (pull) mode, revolute x/y together the bending modes of the
spherical joint, revolute z the torsion. Each is held by the engine's explicit PD law with the
stiffness of eq. 1 and damping ``zeta * 2 sqrt(K m)`` around a rest position. The rest positions
are the static equilibrium under the mushroom's own weight, so that a mushroom sits exactly at
its bed pose and its root already carries its weight (the spring is compressed by ``m g / K``).

The root body is held to the casing by a fixed constraint. When the Von Mises stress of the
elastic root wrench exceeds S_y (eq. 3) the constraint's force is set to zero (not removed:
``restoreState`` cannot undo a removal), the PD springs are switched off, and the chain's joints
are locked so the near-massless links cannot ring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from ..config import MushroomConfig, SimConfig
from ..mushroom.geometry import cap_points
from ..mushroom.model import RootSection, RootStiffness, root_stiffness
from ..scene import Bed, MushroomSpec, stem_contact_gap_m
from .bullet import Body, Constraint, Pose, World
from .transforms import angle_deg, z_axis

ROOT_JOINTS = (0, 1, 2, 3)  # prismatic z, revolute x, revolute y, revolute z
STEM_LINK = 3               # the stem (cylinder)
CAP_LINK = 4                # the cap (convex dome), fixed to the stem
_LINK_MASS_KG = 1e-4        # intermediate chain links (no shapes)
_LINK_INERTIA = 1e-7        # smaller makes the chain ring at a side load (seen at 1e-8)
_ROOT_MASS_KG = 1e-3
_ROOT_INERTIA = 1e-6
CAP_RGBA = (0.93, 0.88, 0.78, 1.0)
STEM_RGBA = (0.97, 0.95, 0.9, 1.0)


@dataclass(frozen=True)
class RootWrench:
    """Elastic root wrench (spring part of the PD law only: damping would let fast jerks spike it)."""

    axial_N: float
    bending_Nm: float
    torque_Nm: float


def _hull_mesh(points: np.ndarray) -> tuple[list[list[float]], list[int]]:
    """Outward-wound triangles of the convex hull of ``points`` (for a visual mesh)."""
    hull = ConvexHull(points)
    indices: list[int] = []
    for simplex, eq in zip(hull.simplices, hull.equations, strict=True):
        a, b, c = points[simplex]
        normal = np.cross(b - a, c - a)
        tri = list(simplex) if np.dot(normal, eq[:3]) > 0 else [simplex[0], simplex[2], simplex[1]]
        indices.extend(int(i) for i in tri)
    return points.tolist(), indices


class SimMushroom:
    """One mushroom in a World."""

    def __init__(self, world: World, spec: MushroomSpec, material: MushroomConfig, sim_cfg: SimConfig,
                 bed: Bed | None = None) -> None:
        self.world, self.spec, self.material = world, spec, material
        self.bed = bed or Bed()
        self.section = RootSection(spec.stem_diameter)
        self.stiffness: RootStiffness = root_stiffness(spec.stem_diameter, material)
        self.props = spec.mass_properties(material)
        self.stem_props = spec.mass_properties(material, "stem")
        self.cap_props = spec.mass_properties(material, "cap")
        self.body = self._build(sim_cfg)
        self._set_gains()
        self.root_constraint: Constraint = world.fixed_constraint(
            self.body, -1, None, -1, Pose.of((0, 0, 0)), Pose.of(spec.position, spec.orientation),
            max_force_N=1e4)
        self.attached = True
        self.lock_q = np.zeros(len(ROOT_JOINTS))
        self._rest_axis = spec.axis

    # -- construction
    def _build(self, sim_cfg: SimConfig) -> Body:
        s, w = self.spec, self.world
        gap = stem_contact_gap_m(self.bed, s, sim_cfg.stem_contact_gap_m)  # clear of a rough casing too
        stem_len = s.stem_height - gap
        # A coarse hull for contacts (the finger-cap contact dominates the step: 4 x 16 points
        # cost ~55 us a step against ~85 us at 6 x 24), a fine one for the pictures.
        pts = cap_points(s.cap_diameter, s.cap_height, z0=s.stem_height, rings=4, segments=16)
        fine = cap_points(s.cap_diameter, s.cap_height, z0=s.stem_height)
        col_stem = w.collision_shape(shapeType=pybullet.GEOM_CYLINDER, radius=s.stem_diameter / 2.0,
                                     height=stem_len, collisionFramePosition=[0, 0, gap + stem_len / 2.0])
        col_cap = w.collision_shape(shapeType=pybullet.GEOM_MESH, vertices=pts.tolist())
        verts, idx = _hull_mesh(fine)
        vis_stem = w.visual_shape(shapeType=pybullet.GEOM_CYLINDER, radius=s.stem_diameter / 2.0,
                                  length=s.stem_height, rgbaColor=STEM_RGBA,
                                  visualFramePosition=[0, 0, s.stem_height / 2.0])
        vis_cap = w.visual_shape(shapeType=pybullet.GEOM_MESH, vertices=verts, indices=idx, rgbaColor=CAP_RGBA)
        n = 5
        body = w.multibody(
            baseMass=_ROOT_MASS_KG, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            basePosition=list(s.position), baseOrientation=list(s.orientation),
            linkMasses=[_LINK_MASS_KG] * 3 + [self.stem_props.mass_kg, self.cap_props.mass_kg],
            linkCollisionShapeIndices=[-1, -1, -1, col_stem, col_cap],
            linkVisualShapeIndices=[-1, -1, -1, vis_stem, vis_cap],
            linkPositions=[[0, 0, 0]] * n, linkOrientations=[[0, 0, 0, 1]] * n,
            linkInertialFramePositions=[[0, 0, 0]] * 3 + [self.stem_props.com_m.tolist(),
                                                          self.cap_props.com_m.tolist()],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0, 1, 2, 3, 4],
            linkJointTypes=[pybullet.JOINT_PRISMATIC, pybullet.JOINT_REVOLUTE, pybullet.JOINT_REVOLUTE,
                            pybullet.JOINT_REVOLUTE, pybullet.JOINT_FIXED],
            linkJointAxis=[[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]],
        )
        # PyBullet derives inertia from collision shapes (or a default without one); set it.
        body.dynamics(-1, mass=_ROOT_MASS_KG, localInertiaDiagonal=[_ROOT_INERTIA] * 3)
        for link in range(3):
            body.dynamics(link, mass=_LINK_MASS_KG, localInertiaDiagonal=[_LINK_INERTIA] * 3)
        m = self.material
        body.dynamics(STEM_LINK, mass=self.stem_props.mass_kg,
                      localInertiaDiagonal=self.stem_props.inertia_kg_m2.tolist(),
                      lateralFriction=m.cap_lateral_friction)
        body.dynamics(CAP_LINK, mass=self.cap_props.mass_kg, localInertiaDiagonal=self.cap_props.inertia_kg_m2.tolist(),
                      lateralFriction=m.cap_lateral_friction, spinningFriction=m.cap_spinning_friction,
                      rollingFriction=0.0, restitution=m.cap_restitution,
                      contactStiffness=m.cap_contact_stiffness_N_m, contactDamping=m.cap_contact_damping_Ns_m)
        # Damping is per body in PyBullet, and passing it resets the call's link index to the base
        # (so it must never share a call with per-link values).
        body.dynamics(-1, linearDamping=0.0, angularDamping=0.0)
        return body

    def _set_gains(self) -> None:
        k, m = self.stiffness, self.props
        zc = float(m.com_m[2])
        inertia_bend = float(m.inertia_kg_m2[0]) + m.mass_kg * zc * zc  # about the root
        inertia_twist = float(m.inertia_kg_m2[2])
        self.kp = np.array([k.pull_N_m, k.bend_Nm_rad, k.bend_Nm_rad, k.rot_Nm_rad])
        eff = np.array([m.mass_kg, inertia_bend, inertia_bend, inertia_twist])
        self.kd = self.material.damping_ratio * 2.0 * np.sqrt(self.kp * eff)
        # Static equilibrium at the bed pose: the springs' rest positions balance the weight.
        g = self.world.cfg.gravity_m_s2
        rot = Rotation.from_quat(self.spec.orientation)
        g_local = rot.inv().apply([0.0, 0.0, -g])
        weight = m.mass_kg * g_local                       # force on the stem and cap, local frame
        torque = np.cross(m.com_m, weight)                 # gravity torque about the root
        chain = 3 * _LINK_MASS_KG * g_local[2]             # the chain links sit on the root point
        self.rest = np.array([-(weight[2] + chain) / k.pull_N_m, -torque[0] / k.bend_Nm_rad,
                              -torque[1] / k.bend_Nm_rad, 0.0])
        self.body.disable_motors(ROOT_JOINTS)
        self._apply_pd()

    def _apply_pd(self) -> None:
        self.body.pd_control(ROOT_JOINTS, self.rest, self.kp, self.kd, [1e3] * 4)

    # -- state
    def root_wrench(self, q: np.ndarray | None = None) -> RootWrench:
        """Elastic wrench: axial force N (tension +), bending moment |M_b|, torque T."""
        if q is None:
            q, _ = self.body.joint_states(ROOT_JOINTS)
        spring = self.kp * (q - self.rest)
        return RootWrench(float(spring[0]), float(math.hypot(spring[1], spring[2])), float(spring[3]))

    def von_mises(self) -> float:
        """Eq. 2 on the elastic wrench, in scalar arithmetic: this runs after every physics step
        for every attached mushroom (``root_stress`` is the vectorised reference; tested equal)."""
        states = self.body.p.getJointStates(self.body.uid, ROOT_JOINTS)
        kp, rest, sec = self.kp, self.rest, self.section
        axial = kp[0] * (states[0][0] - rest[0]) / sec.area_m2
        bend = math.hypot(kp[1] * (states[1][0] - rest[1]), kp[2] * (states[2][0] - rest[2]))
        sigma_x = max(axial + bend * sec.fibre_m / sec.second_moment_m4, 0.0)
        tau = abs(kp[3] * (states[3][0] - rest[3])) * sec.fibre_m / sec.polar_moment_m4
        return math.sqrt(sigma_x * sigma_x + 3.0 * tau * tau)

    def joint_positions(self) -> np.ndarray:
        return self.body.joint_states(ROOT_JOINTS)[0]

    def detach(self, lock_q: np.ndarray | None = None) -> None:
        """Root failure: free the mushroom from the casing (eq. 3) and lock the chain's joints
        (at ``lock_q``, by default where they are now)."""
        self.root_constraint.set_max_force(0.0)
        self.lock_q = self.joint_positions() if lock_q is None else np.asarray(lock_q)
        self.body.pd_control(ROOT_JOINTS, self.rest, self.kp, self.kd, [0.0] * 4)  # springs off
        self.body.position_control(ROOT_JOINTS, self.lock_q.tolist(), [50.0] * 4)
        self.attached = False

    def reattach(self) -> None:
        """Python-side re-sync after restoring a state in which this mushroom was attached."""
        self.root_constraint.set_max_force(1e4)
        self.body.disable_motors(ROOT_JOINTS)  # release the lock motors
        self._apply_pd()
        self.attached = True

    # -- poses
    def stem_pose(self) -> Pose:
        """Pose of the stem link frame (origin at the root point, +z the stem axis)."""
        return self.body.link_pose(STEM_LINK)

    def axis(self) -> np.ndarray:
        return z_axis(self.stem_pose().orientation)

    def point_on_axis(self, height_m: float) -> np.ndarray:
        """The point ``height_m`` up the stem axis from the root, world frame."""
        pose = self.stem_pose()
        return pose.position + height_m * z_axis(pose.orientation)

    @property
    def apex_height_m(self) -> float:
        """Distance from the root point up the axis to the cap apex."""
        return self.spec.stem_height + self.spec.cap_height

    def apex(self) -> np.ndarray:
        return self.point_on_axis(self.apex_height_m)

    def cap_centre(self) -> np.ndarray:
        """Centre of the cap underside (the stem top), world frame."""
        return self.point_on_axis(self.spec.stem_height)

    def tilt_deg(self) -> float:
        """Angle between the stem axis now and its rest axis in the bed."""
        return angle_deg(self.axis(), self._rest_axis)

    def axis_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(root point, stem axis, tilt in deg) from one link query: what ``point_on_axis``,
        ``apex`` and ``tilt_deg`` each query on their own (the rollouts read all three every step)."""
        pose = self.stem_pose()
        axis = z_axis(pose.orientation)
        return pose.position, axis, angle_deg(axis, self._rest_axis)
