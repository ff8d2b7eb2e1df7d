"""A floating parallel-jaw gripper with the Franka hand's geometry (paper section III-A: "we only
include the gripper by defining a fixed constraint in the flange frame", as VGN does).

Frames. The hand's base frame is the *flange*: +z points along the approach direction (from
the flange towards the finger tips), the fingers close along the hand's y axis. The tool centre
point (TCP, the middle between the finger pads) lies ``TCP_OFFSET_M`` along +z, as on the Panda
(0.1034 m). A top-down grasp therefore has the flange's +z pointing along world -z.

The fingers are prismatic joints (0 to ``max_opening/2`` each) under PyBullet's force-limited
position motor, coupled by a gear constraint as the Franka hand's rack couples them.
``close(force_N)`` drives both fingers shut with a force limit of ``force_N / 2`` each, so a cap
held between them feels a total squeeze ``force_N``; the motors' hard limit
(``finger_max_force_N``) leaves head-room far above f_safe so that staying safe is up to
whoever commands the grip. ``finger_forces`` reads the contact normal forces on each finger.
"""

from __future__ import annotations

import numpy as np
import pybullet

from ..config import GripperConfig
from ..hand import FINGER_JOINT_Z_M, HAND_HALF_EXTENTS, tcp_of
from .bullet import Body, Pose, World

LEFT, RIGHT = 0, 1           # finger link indices
FINGERS = (LEFT, RIGHT)
HAND_RGBA = (0.85, 0.85, 0.88, 1.0)
FINGER_RGBA = (0.25, 0.25, 0.28, 1.0)


class Gripper:
    """The floating hand, moved through a fixed constraint at its flange."""

    def __init__(self, world: World, cfg: GripperConfig, pose: Pose, opening_m: float | None = None,
                 mount: tuple[Body, int] | None = None, close_speed_m_s: float | None = None) -> None:
        """``mount`` = (arm body, link): fix the flange to that link's frame (an arm's hand flange)
        instead of to a world target; such a hand moves only with its arm. ``close_speed_m_s``:
        the fingers' speed when they close (a grasp command's speed); None: ``finger_speed_m_s``."""
        self.world, self.cfg = world, cfg
        self.close_speed_m_s = cfg.finger_speed_m_s if close_speed_m_s is None else float(close_speed_m_s)
        self.mount = mount
        if mount is not None:
            pose = mount[0].link_pose(mount[1])
        self.body = self._build(pose)
        opening = cfg.max_opening_m if opening_m is None else opening_m
        for j in FINGERS:
            self.body.reset_joint(j, opening / 2.0)
        # The Franka hand drives both fingers through one rack: their sum (the opening) is force
        # controlled, their difference is rigid. Without this coupling two saturated finger
        # motors would let a gripped cap slide sideways for free.
        self.coupling = world.gear_constraint(self.body, LEFT, RIGHT, ratio=-1.0, max_force_N=100.0)
        self.target = pose
        if mount is None:
            self.flange = world.fixed_constraint(self.body, -1, None, -1, Pose.of((0, 0, 0)), pose,
                                                 max_force_N=cfg.flange_max_force_N)
        else:
            arm, link = mount
            # PyBullet places a constraint's frame relative to the link's centre of mass: the link
            # frame itself, seen from there, is the inverse of the link's inertial offset
            info = world.p.getDynamicsInfo(arm.uid, link)
            pos, orn = world.p.invertTransform(info[3], info[4])
            self.flange = world.fixed_constraint(self.body, -1, arm, link, Pose.of((0, 0, 0)), Pose.of(pos, orn),
                                                 max_force_N=cfg.mount_max_force_N)
        self.grip_force_N = 0.0
        self.finger_target_m = opening / 2.0
        self._command_fingers()

    def _build(self, pose: Pose) -> Body:
        w, c = self.world, self.cfg
        hand_z = FINGER_JOINT_Z_M - HAND_HALF_EXTENTS[2]
        col_hand = w.collision_shape(shapeType=pybullet.GEOM_BOX, halfExtents=HAND_HALF_EXTENTS,
                                     collisionFramePosition=[0, 0, hand_z])
        vis_hand = w.visual_shape(shapeType=pybullet.GEOM_BOX, halfExtents=HAND_HALF_EXTENTS,
                                  visualFramePosition=[0, 0, hand_z], rgbaColor=HAND_RGBA)
        half = [c.finger_width_m / 2.0, c.finger_thickness_m / 2.0, c.finger_length_m / 2.0]
        shapes, visuals = [], []
        for side in (1.0, -1.0):  # finger pad's inner face at y = +-q
            centre = [0.0, side * c.finger_thickness_m / 2.0, c.finger_length_m / 2.0]
            shapes.append(w.collision_shape(shapeType=pybullet.GEOM_BOX, halfExtents=half,
                                            collisionFramePosition=centre))
            visuals.append(w.visual_shape(shapeType=pybullet.GEOM_BOX, halfExtents=half,
                                          visualFramePosition=centre, rgbaColor=FINGER_RGBA))
        body = w.multibody(
            baseMass=c.hand_mass_kg, baseCollisionShapeIndex=col_hand, baseVisualShapeIndex=vis_hand,
            basePosition=pose.position.tolist(), baseOrientation=pose.orientation.tolist(),
            linkMasses=[c.finger_mass_kg] * 2, linkCollisionShapeIndices=shapes,
            linkVisualShapeIndices=visuals,
            linkPositions=[[0, 0, FINGER_JOINT_Z_M]] * 2, linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, c.finger_length_m / 2.0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pybullet.JOINT_PRISMATIC] * 2, linkJointAxis=[[0, 1, 0], [0, -1, 0]])
        for link in FINGERS:
            body.dynamics(link, lateralFriction=c.finger_friction, spinningFriction=0.001,
                          jointLowerLimit=0.0, jointUpperLimit=c.max_opening_m / 2.0)
        return body

    # -- commands
    def move_to(self, pose: Pose) -> None:
        """Set the flange target; the constraint pulls the hand there."""
        if self.mount is not None:
            raise RuntimeError("a hand mounted on an arm moves with the arm, not by a flange target")
        self.target = pose
        self.flange.move_child_frame(pose)

    def drive(self, position: list[float], orientation: tuple[float, ...]) -> None:
        """``move_to`` for the stepping loop: a flange target as plain floats, no ``target``
        bookkeeping (the caller sets ``target`` once it has driven the whole path)."""
        if self.mount is not None:
            raise RuntimeError("a hand mounted on an arm moves with the arm, not by a flange target")
        self.flange.move_raw(position, orientation)

    def close(self, force_N: float) -> None:
        """Drive the fingers shut with a total squeeze of ``force_N`` (``force_N / 2`` each)."""
        self.grip_force_N = float(np.clip(force_N, 0.0, 2.0 * self.cfg.finger_max_force_N))
        self.finger_target_m = 0.0
        self._command_fingers()

    def open(self, opening_m: float | None = None) -> None:
        opening = self.cfg.max_opening_m if opening_m is None else opening_m
        self.finger_target_m = opening / 2.0
        self.grip_force_N = self.cfg.finger_max_force_N * 2.0
        self._command_fingers()

    def _command_fingers(self) -> None:
        force = max(self.grip_force_N / 2.0, 0.0)
        speed = self.close_speed_m_s if self.finger_target_m == 0.0 else self.cfg.finger_speed_m_s
        self.body.position_control(FINGERS, [self.finger_target_m] * 2, [force] * 2, max_velocity=speed)

    def resync(self, target: Pose, grip_force_N: float, finger_target_m: float) -> None:
        """Re-apply Python-side commands after a state restore."""
        self.target, self.grip_force_N, self.finger_target_m = target, grip_force_N, finger_target_m
        if self.mount is None:
            self.flange.move_child_frame(target)
        self._command_fingers()

    # -- readings
    def pose(self) -> Pose:
        return self.body.pose()

    def tcp(self) -> np.ndarray:
        return tcp_of(self.pose())

    def opening_m(self) -> float:
        q, _ = self.body.joint_states(FINGERS)
        return float(q.sum())

    def finger_forces(self, other: Body, link: int | None = None) -> np.ndarray:
        """Normal contact force (N) of each finger on ``other`` (optionally one of its links)."""
        out = np.zeros(2)
        for i, finger in enumerate(FINGERS):
            for c in self.world.contacts(self.body, other, link_a=finger, link_b=link):
                out[i] += c[9]
        return out
