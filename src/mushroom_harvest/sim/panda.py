"""The Franka Emika Panda arm in PyBullet, with the project's Franka-like hand on its flange.

The arm is pybullet_data's ``franka_panda/panda.urdf`` (kinematics, masses, joint limits of the
real arm). That file's own hand and fingers are hidden and take no part in collisions: the hand is
``sim.gripper.Gripper`` (the same geometry, force-limited gear-coupled fingers and force readings
the planner's master simulation uses), fixed to the URDF's ``panda_hand`` frame by a stiff
constraint. So the hand that uproots a mushroom in the "real world" is the hand the plan was made
for; what differs is everything around it: the arm's dynamics and tracking, the perception error and
the mushrooms' true parameters.

Limits are the Panda's datasheet values (joint position limits from the URDF, velocity
2.175 / 2.61 rad/s, acceleration 15 / 7.5 / 10 / 12.5 / 15 / 20 / 20 rad/s^2, torque 87 / 12 N m).
The arm runs under PyBullet's joint position control with those torque limits, tracking a
time-parameterised joint trajectory interpolated every physics step.
"""

from __future__ import annotations

import os

import numpy as np
import pybullet
import pybullet_data

from ..panda import ARM_JOINTS, LIMITS, PARK_Q
from .bullet import Body, Pose, World

PANDA_URDF = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
HAND_LINK = 8                      # panda_hand: the frame the project's hand is mounted in
HIDDEN_LINKS = (8, 9, 10, 11)      # the URDF's hand, fingers and grasp target
ARM_LINKS = tuple(range(-1, 8))    # base and links 1-8 (what collides)


def load_panda(world: World, base: Pose) -> Body:
    """The URDF arm, fixed at ``base``, with its own hand hidden and collision-free."""
    p = world.p
    uid = p.loadURDF(PANDA_URDF, base.position.tolist(), base.orientation.tolist(), useFixedBase=True,
                     flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
    body = Body(world, uid)
    for link in HIDDEN_LINKS:
        p.changeVisualShape(uid, link, rgbaColor=[0, 0, 0, 0])
        p.setCollisionFilterGroupMask(uid, link, 0, 0)
        p.changeDynamics(uid, link, mass=1e-3)   # the project's hand carries the hand's mass
    return body


class PandaArm:
    """The arm under joint position control; ``command`` sets the joint targets each physics step."""

    def __init__(self, world: World, base: Pose, position_gain: float = 0.3, velocity_gain: float = 1.0) -> None:
        self.world = world
        self.body = load_panda(world, base)
        self.base = base
        self.position_gain, self.velocity_gain = position_gain, velocity_gain
        self.reset(PARK_Q)

    def reset(self, q: np.ndarray) -> None:
        """Put the arm at ``q`` at rest (no motion) and hold it there."""
        for j, v in zip(ARM_JOINTS, q, strict=True):
            self.body.reset_joint(j, float(v))
        self.command(np.asarray(q, dtype=float), np.zeros(7))

    def command(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Track joint positions ``q`` with feed-forward velocities ``qd`` within the torque limits."""
        self.world.p.setJointMotorControlArray(
            self.body.uid, list(ARM_JOINTS), pybullet.POSITION_CONTROL, targetPositions=list(map(float, q)),
            targetVelocities=list(map(float, qd)), forces=LIMITS.torque.tolist(),
            positionGains=[self.position_gain] * 7, velocityGains=[self.velocity_gain] * 7)

    def q(self) -> np.ndarray:
        return self.body.joint_states(ARM_JOINTS)[0]

    def qd(self) -> np.ndarray:
        return self.body.joint_states(ARM_JOINTS)[1]

    def hand_pose(self) -> Pose:
        return self.body.link_pose(HAND_LINK)

    def translation_step(self, q: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The joint motion (rad) that moves the hand one metre along the world ``direction`` at the
        arm configuration ``q`` without turning it: the least-norm solution of J dq = (direction, 0),
        J the hand's 6x7 geometric Jacobian (PyBullet's), valid for small moves about ``q``."""
        p = self.world.p
        movable = [j for j in range(p.getNumJoints(self.body.uid)) if p.getJointInfo(self.body.uid, j)[2]
                   != pybullet.JOINT_FIXED]
        positions = [float(q[ARM_JOINTS.index(j)]) if j in ARM_JOINTS else p.getJointState(self.body.uid, j)[0]
                     for j in movable]
        zeros = [0.0] * len(movable)
        lin, ang = p.calculateJacobian(self.body.uid, HAND_LINK, [0.0, 0.0, 0.0], positions, zeros, zeros)
        arm = [movable.index(j) for j in ARM_JOINTS]
        jac = np.vstack([np.asarray(lin)[:, arm], np.asarray(ang)[:, arm]])
        return np.linalg.pinv(jac) @ np.concatenate([np.asarray(direction, dtype=float), np.zeros(3)])
