"""The planner's kinematic model of the cell: the Panda, its hand and the obstacles it knows of.

A separate PyBullet client that is never stepped: joint values are set directly, and collisions
are read with ``getClosestPoints``. It holds only what perception recovered (the casing plane and
the *estimated* mushrooms), never the real world's bodies, so the motions are planned on the same
information a real robot would have.

Inverse kinematics is PyBullet's damped-least-squares ``calculateInverseKinematics`` on the arm's
``panda_hand`` link with the joint limits as its null-space bounds, iterated from the last solution
until forward kinematics matches the target (``IK_POSITION_TOL_M``, ``IK_ANGLE_TOL_DEG``); a
solution that does not converge or leaves the joint limits is refused with the reason.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pybullet
from scipy.spatial.transform import Rotation

from ..config import Config
from ..hand import TCP_OFFSET_M
from ..panda import ARM_JOINTS, LIMITS
from ..scene import Bed, MushroomSpec
from .bullet import Body, Pose, World
from .gripper import Gripper
from .panda import ARM_LINKS, HAND_LINK, load_panda

IK_POSITION_TOL_M = 5e-4
IK_ANGLE_TOL_DEG = 0.5
IK_ROUNDS = 30
IK_FINE_M = 1e-5
IK_FINE_DEG = 0.01
_REST = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


class UnreachableError(RuntimeError):
    """A pose the arm cannot take (out of reach, joint limits, or in collision); the message says why."""


def flange_of_tcp(position: np.ndarray, orientation: np.ndarray) -> Pose:
    """The hand frame whose TCP is at ``position`` (TCP 0.1034 m along the hand's +z)."""
    rot = Rotation.from_quat(orientation)
    return Pose(np.asarray(position, dtype=float) - rot.apply([0.0, 0.0, TCP_OFFSET_M]),
                np.asarray(orientation, dtype=float))


def angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    return float(np.degrees((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()))


class ArmModel:
    """Kinematics and collision checks of the arm in the cell as perceived."""

    def __init__(self, cfg: Config, base: Pose, bed: Bed, obstacles: Sequence[MushroomSpec] = ()) -> None:
        self.cfg = cfg
        self.world = World(cfg.sim)
        self.p = self.world.p
        self.arm = load_panda(self.world, base)
        self.hand = Gripper(self.world, cfg.gripper, Pose.of((0, 0, 1)))
        self.p.removeConstraint(self.hand.flange.uid)       # placed by hand, never simulated
        self.p.removeConstraint(self.hand.coupling.uid)
        self.bed = bed
        self.casing = self._casing(bed)
        self.mushrooms: dict[int, Body] = {}
        for spec in obstacles:
            self.add_mushroom(spec)
        self.ignored: set[int] = set()
        self.payload: Body | None = None
        self.checks = 0

    # -- the cell
    def _casing(self, bed: Bed) -> Body:
        if not bed.casing.is_flat:  # a rough casing: the real world's height field
            return self.world.heightfield(bed.surface.grid())
        half = [bed.size[0] / 2.0 + 0.05, bed.size[1] / 2.0 + 0.05, 0.01]
        col = self.world.collision_shape(shapeType=pybullet.GEOM_BOX, halfExtents=half)
        return self.world.multibody(baseMass=0.0, baseCollisionShapeIndex=col,
                                    basePosition=[0.0, 0.0, bed.casing_height - 0.01])

    def add_mushroom(self, spec: MushroomSpec) -> None:
        """A cylinder around the whole mushroom (cap radius, stem base to apex) on its axis."""
        length = spec.stem_height + spec.cap_height
        col = self.world.collision_shape(shapeType=pybullet.GEOM_CYLINDER, radius=spec.cap_diameter / 2.0,
                                         height=length)
        centre = np.asarray(spec.position) + spec.axis * (length / 2.0)
        self.mushrooms[spec.id] = self.world.multibody(baseMass=0.0, baseCollisionShapeIndex=col,
                                                       basePosition=centre.tolist(),
                                                       baseOrientation=list(spec.orientation))

    def carry(self, spec: MushroomSpec | None) -> None:
        """Plan with ``spec`` held in the hand (a cylinder hanging from the TCP), or with none."""
        if self.payload is not None:
            self.p.removeBody(self.payload.uid)
            self.payload = None
        if spec is None:
            return
        length = spec.stem_height + spec.cap_height
        col = self.world.collision_shape(shapeType=pybullet.GEOM_CYLINDER, radius=spec.cap_diameter / 2.0,
                                         height=length)
        self.payload = self.world.multibody(baseMass=0.0, baseCollisionShapeIndex=col, basePosition=[0, 0, 5])
        self._payload_length = length

    # -- kinematics
    def set_q(self, q: np.ndarray, opening_m: float | None = None) -> Pose:
        """Put the model arm (and its hand, and a carried mushroom) at ``q``; returns the hand pose."""
        for j, v in zip(ARM_JOINTS, q, strict=True):
            self.p.resetJointState(self.arm.uid, j, float(v))
        hand = self.arm.link_pose(HAND_LINK)
        self.hand.body.set_pose(hand)
        if opening_m is not None:
            for finger in (0, 1):
                self.hand.body.reset_joint(finger, opening_m / 2.0)
        if self.payload is not None:
            rot = Rotation.from_quat(hand.orientation)
            tcp = hand.position + rot.apply([0.0, 0.0, TCP_OFFSET_M])
            self.payload.set_pose(Pose(tcp + np.array([0.0, 0.0, -self._payload_length / 2.0 + 0.01]),
                                       np.array([0.0, 0.0, 0.0, 1.0])))
        return hand

    def body_points(self, q: np.ndarray, per_link: int = 3) -> np.ndarray:
        """Points along the arm at ``q`` (its link origins and ``per_link`` between each pair, then
        the hand's and the TCP's), for a coarse check of what the arm hides (``perception.scan.hides_bed``)."""
        hand = self.set_q(q)
        states = self.p.getLinkStates(self.arm.uid, list(range(self.p.getNumJoints(self.arm.uid))),
                                      computeForwardKinematics=1)
        origins = np.array([self.arm.link_pose(-1).position] + [s[4] for s in states])
        tcp = hand.position + Rotation.from_quat(hand.orientation).apply([0.0, 0.0, TCP_OFFSET_M])
        origins = np.vstack([origins, hand.position, tcp])
        s = np.linspace(0.0, 1.0, per_link + 2)[:-1]
        inner = origins[:-1, None, :] + s[None, :, None] * (origins[1:] - origins[:-1])[:, None, :]
        return np.vstack([inner.reshape(-1, 3), origins[-1:]])

    def fk(self, q: np.ndarray) -> Pose:
        return self.set_q(q)

    def ik(self, tcp_position: np.ndarray, orientation: np.ndarray, seed_q: np.ndarray | None = None,
           restarts: int = 0) -> np.ndarray:
        """Joint values that put the TCP at ``tcp_position`` with hand ``orientation``; raises UnreachableError.
        ``restarts`` > 0 tries again from the rest posture and from seeded random postures when the
        seed does not converge (not for dense paths, where a jump to another branch would be worse)."""
        seeds = [seed_q] + [_REST] * min(restarts, 1)
        rng = np.random.default_rng(0)
        seeds += [rng.uniform(LIMITS.lower, LIMITS.upper) for _ in range(max(restarts - 1, 0))]
        for k, seed in enumerate(seeds):
            try:
                return self._ik(tcp_position, orientation, seed)
            except UnreachableError:
                if k == len(seeds) - 1:
                    raise
        raise AssertionError("unreachable")

    def _ik(self, tcp_position: np.ndarray, orientation: np.ndarray, seed_q: np.ndarray | None) -> np.ndarray:
        target = flange_of_tcp(tcp_position, orientation)
        q = np.asarray(_REST if seed_q is None else seed_q, dtype=float).copy()
        ranges = (LIMITS.upper - LIMITS.lower).tolist()
        best, best_m, best_deg = q, np.inf, np.inf
        for _ in range(IK_ROUNDS):
            self.set_q(q)
            sol = self.p.calculateInverseKinematics(
                self.arm.uid, HAND_LINK, target.position.tolist(), target.orientation.tolist(),
                lowerLimits=[*LIMITS.lower.tolist(), 0.0, 0.0], upperLimits=[*LIMITS.upper.tolist(), 0.04, 0.04],
                jointRanges=[*ranges, 0.04, 0.04], restPoses=[*q.tolist(), 0.0, 0.0],
                maxNumIterations=100, residualThreshold=1e-7)
            q = np.clip(np.asarray(sol[:7]), LIMITS.lower, LIMITS.upper)
            pose = self.fk(q)
            err_m = float(np.linalg.norm(pose.position - target.position))
            err_deg = angle_deg(pose.orientation, target.orientation)
            if err_m + 1e-3 * err_deg < best_m + 1e-3 * best_deg:
                best, best_m, best_deg = q, err_m, err_deg
            if err_m < IK_FINE_M and err_deg < IK_FINE_DEG:   # converged: dense paths need it smooth
                break
        if best_m < IK_POSITION_TOL_M and best_deg < IK_ANGLE_TOL_DEG:
            return best
        err_m, err_deg = best_m, best_deg
        reach = float(np.linalg.norm(target.position - self.arm.pose().position))
        raise UnreachableError(f"no IK solution for the TCP at {np.round(tcp_position, 3).tolist()} m: best "
                          f"{err_m * 1e3:.1f} mm / {err_deg:.1f} deg off within the joint limits (hand "
                          f"{reach:.3f} m from the base; the Panda reaches ~0.855 m)")

    # -- collisions
    def collisions(self, q: np.ndarray, opening_m: float | None = None, margin_m: float | None = None,
                   casing_margin_m: float | None = None) -> list[str]:
        """What the arm, the hand or the carried mushroom at ``q`` comes within ``margin_m`` of
        (``casing_margin_m`` of the casing; default ``margin_m``), as ``mover-obstacle`` pairs."""
        self.checks += 1
        margin = self.cfg.harvest.collision_margin_m if margin_m is None else margin_m
        casing_margin = margin if casing_margin_m is None else casing_margin_m
        self.set_q(q, opening_m)
        hits: list[str] = []
        movers = [("arm", self.arm), ("hand", self.hand.body)]
        if self.payload is not None:
            movers.append(("payload", self.payload))
        obstacles = [("casing", self.casing)] + [(f"mushroom {i}", b) for i, b in self.mushrooms.items()
                                                 if i not in self.ignored]
        for name, mover in movers:
            for oname, obstacle in obstacles:
                if name == "payload" and oname == "casing":
                    continue
                pts = self.p.getClosestPoints(mover.uid, obstacle.uid,
                                              casing_margin if oname == "casing" else margin)
                if name == "arm":
                    pts = [c for c in pts if c[3] in ARM_LINKS]
                if pts:
                    hits.append(f"{name}-{oname}")
        return hits

    def valid(self, q: np.ndarray, opening_m: float | None = None) -> bool:
        return LIMITS.within(q) and not self.collisions(q, opening_m)

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> ArmModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
