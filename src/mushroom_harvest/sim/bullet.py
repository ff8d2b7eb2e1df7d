"""A thin object layer over PyBullet, in the spirit of VGN's ``btsim.py``.

``World`` owns one physics client; ``Body`` and ``Constraint`` wrap the integer ids so that no
other module juggles them. Everything that talks to ``pybullet`` directly lives in ``sim/``.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence

import numpy as np
import pybullet
import pybullet_utils.bullet_client as bc

from .._native import quiet_native_output
from ..casing import HeightGrid
from ..config import SimConfig
from ..pose import Pose


class _Client(bc.BulletClient):
    """PyBullet's client wrapper, safe to collect if its connection was interrupted.

    ``BulletClient.__del__`` reads ``self._client``, which ``__init__`` sets only once
    ``pybullet.connect`` returns. A Ctrl-C or SIGTERM (the command line raises KeyboardInterrupt
    for both) that lands while a world is being built left an object without it, and collecting
    it printed a traceback ("Exception ignored in BulletClient.__del__") after the run's stop
    line. The class-level ``-1`` (pybullet's "not connected") makes that object's clean-up a
    no-op."""

    _client: int = -1


class World:
    """One PyBullet client with the paper's Table IV settings."""

    def __init__(self, cfg: SimConfig, gui: bool = False) -> None:
        self.cfg = cfg
        with quiet_native_output():
            self.p = _Client(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
            # The explicit PD law (tau = kp (q* - q) + kd (qd* - qd)) runs inside the engine.
            self._pd_plugin = self.p.loadPlugin("pdControlPlugin")
        self.p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.physics_dt_s, numSolverIterations=cfg.solver_iterations,
            frictionERP=cfg.friction_erp, deterministicOverlappingPairs=1, numSubSteps=0)
        self.p.setGravity(0.0, 0.0, -cfg.gravity_m_s2)
        self.time_s = 0.0
        self.dt_s = cfg.physics_dt_s
        # The hot calls bound once: BulletClient looks every call up by name (~1.3 us each).
        self.client_id: int = self.p._client
        self._step = functools.partial(pybullet.stepSimulation, physicsClientId=self.client_id)

    # -- stepping and state
    def step(self) -> None:
        self._step()
        self.time_s += self.dt_s

    def set_time_step(self, dt_s: float) -> None:
        """Change the physics step (not part of a saved state: the caller restores it)."""
        if dt_s != self.dt_s:
            self.p.setPhysicsEngineParameter(fixedTimeStep=dt_s)
            self.dt_s = dt_s

    def save_state(self) -> int:
        return self.p.saveState()

    def restore_state(self, state_id: int) -> None:
        self.p.restoreState(stateId=state_id)

    def remove_state(self, state_id: int) -> None:
        self.p.removeState(state_id)

    def save_bullet(self, path: str) -> None:
        self.p.saveBullet(path)

    def restore_bullet(self, path: str) -> None:
        self.p.restoreState(fileName=path)

    def close(self) -> None:
        with contextlib.suppress(pybullet.error):
            self.p.disconnect()

    # -- building
    def collision_shape(self, **kwargs: object) -> int:
        return self.p.createCollisionShape(**kwargs)

    def collision_shapes(self, **kwargs: object) -> int:
        return self.p.createCollisionShapeArray(**kwargs)

    def visual_shape(self, **kwargs: object) -> int:
        return self.p.createVisualShape(**kwargs)

    def visual_shapes(self, **kwargs: object) -> int:
        return self.p.createVisualShapeArray(**kwargs)

    def multibody(self, **kwargs: object) -> Body:
        return Body(self, self.p.createMultiBody(**kwargs))

    def static_boxes(self, halves: Sequence[Sequence[float]], offsets: Sequence[Sequence[float]],
                     rgba: Sequence[float], position: Sequence[float]) -> Body:
        """One static body of boxes (half extents, offsets from ``position``), all one colour."""
        n = len(halves)
        col = self.collision_shapes(shapeTypes=[pybullet.GEOM_BOX] * n, halfExtents=list(halves),
                                    collisionFramePositions=list(offsets))
        vis = self.visual_shapes(shapeTypes=[pybullet.GEOM_BOX] * n, halfExtents=list(halves),
                                 visualFramePositions=list(offsets), rgbaColors=[list(rgba)] * n)
        return self.multibody(baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                              basePosition=list(position))

    def heightfield(self, grid: HeightGrid, rgba: Sequence[float] | None = None) -> Body:
        """A static height field through ``grid``'s samples (world heights). PyBullet's height field
        (``btHeightfieldTerrainShape``) centres its samples on the body's origin: in x and y about
        the grid's middle, in z about the middle of their lowest and highest value; the grid is
        centred on the world origin, so the body sits at ``(0, 0, (lo + hi) / 2)``. Rows are x
        (``numHeightfieldRows`` = len(x)), the data x fastest. Between samples the engine reads the
        two triangles of each cell."""
        lo, hi = grid.z_range
        dx, dy = grid.spacing_m
        col = self.collision_shape(shapeType=pybullet.GEOM_HEIGHTFIELD, meshScale=[dx, dy, 1.0],
                                   heightfieldData=grid.z.ravel().tolist(), numHeightfieldRows=len(grid.x),
                                   numHeightfieldColumns=len(grid.y))
        body = self.multibody(baseMass=0.0, baseCollisionShapeIndex=col, basePosition=[0.0, 0.0, 0.5 * (lo + hi)])
        if rgba is not None:
            self.p.changeVisualShape(body.uid, -1, rgbaColor=list(rgba))
        return body

    def fixed_constraint(self, parent: Body, parent_link: int, child: Body | None, child_link: int,
                         parent_frame: Pose, child_frame: Pose, max_force_N: float) -> Constraint:
        """A fixed joint between a body link and another (``child=None``: the world)."""
        parent_pos, parent_orn = parent_frame.as_tuple()
        child_pos, child_orn = child_frame.as_tuple()
        cid = self.p.createConstraint(
            parent.uid, parent_link, -1 if child is None else child.uid, child_link, pybullet.JOINT_FIXED,
            jointAxis=[0, 0, 0], parentFramePosition=parent_pos, childFramePosition=child_pos,
            parentFrameOrientation=parent_orn, childFrameOrientation=child_orn)
        c = Constraint(self, cid)
        c.set_max_force(max_force_N)
        return c

    def gear_constraint(self, body: Body, link_a: int, link_b: int, ratio: float, max_force_N: float) -> Constraint:
        """Couple two joints of one body: ``ratio * q_a + q_b = 0`` (PyBullet's JOINT_GEAR)."""
        cid = self.p.createConstraint(body.uid, link_a, body.uid, link_b, pybullet.JOINT_GEAR,
                                      jointAxis=[1, 0, 0], parentFramePosition=[0, 0, 0],
                                      childFramePosition=[0, 0, 0])
        self.p.changeConstraint(cid, gearRatio=ratio, maxForce=max_force_N, erp=0.2)
        c = Constraint(self, cid)
        c.max_force_N = max_force_N
        return c

    # -- queries
    def contacts(self, a: Body, b: Body, link_a: int | None = None, link_b: int | None = None) -> list[tuple]:
        kwargs: dict[str, int] = {"bodyA": a.uid, "bodyB": b.uid}
        if link_a is not None:
            kwargs["linkIndexA"] = link_a
        if link_b is not None:
            kwargs["linkIndexB"] = link_b
        return self.p.getContactPoints(**kwargs)

    def closest_points(self, a: Body, b: Body, distance_m: float) -> list[tuple]:
        return self.p.getClosestPoints(a.uid, b.uid, distance_m)

    def disable_collision(self, a: Body, link_a: int, b: Body, link_b: int) -> None:
        self.p.setCollisionFilterPair(a.uid, b.uid, link_a, link_b, 0)

    def render(self, width: int, height: int, view: Sequence[float], projection: Sequence[float],
               shadow: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (uint8 HxWx3), OpenGL depth buffer (float HxW) and segmentation (int HxW).

        Uses the headless TinyRenderer, which works everywhere without a display or a GPU."""
        _, _, rgba, depth, seg = self.p.getCameraImage(
            width, height, viewMatrix=view, projectionMatrix=projection,
            renderer=pybullet.ER_TINY_RENDERER, shadow=int(shadow))
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
        return rgb, np.asarray(depth, dtype=np.float32).reshape(height, width), \
            np.asarray(seg, dtype=np.int32).reshape(height, width)


class Body:
    """A multibody in a World."""

    def __init__(self, world: World, uid: int) -> None:
        self.world, self.uid = world, uid
        self.p = world.p

    @property
    def num_joints(self) -> int:
        return self.p.getNumJoints(self.uid)

    def pose(self) -> Pose:
        pos, orn = self.p.getBasePositionAndOrientation(self.uid)
        return Pose.of(pos, orn)

    def set_pose(self, pose: Pose) -> None:
        self.p.resetBasePositionAndOrientation(self.uid, *pose.as_tuple())

    def link_pose(self, link: int) -> Pose:
        """World pose of a link's frame (the URDF link frame, not its centre of mass)."""
        if link < 0:
            return self.pose()
        state = self.p.getLinkState(self.uid, link, computeForwardKinematics=1)
        return Pose.of(state[4], state[5])

    def link_com(self, link: int) -> np.ndarray:
        if link < 0:
            return self.pose().position
        return np.asarray(self.p.getLinkState(self.uid, link, computeForwardKinematics=1)[0])

    def link_velocity(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        if link < 0:
            lin, ang = self.p.getBaseVelocity(self.uid)
        else:
            state = self.p.getLinkState(self.uid, link, computeLinkVelocity=1)
            lin, ang = state[6], state[7]
        return np.asarray(lin), np.asarray(ang)

    def joint_states(self, joints: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        states = self.p.getJointStates(self.uid, joints)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def reset_joint(self, joint: int, position: float, velocity: float = 0.0) -> None:
        self.p.resetJointState(self.uid, joint, position, velocity)

    def dynamics(self, link: int, **kwargs: object) -> None:
        """changeDynamics. PyBullet applies the rest of a call to the base once it has seen
        ``linearDamping`` or ``angularDamping`` (body-wide values), so those are refused on links."""
        if link >= 0 and ("linearDamping" in kwargs or "angularDamping" in kwargs):
            raise ValueError("linearDamping/angularDamping are per body: set them on link -1 in a call of their own")
        self.p.changeDynamics(self.uid, link, **kwargs)

    def disable_motors(self, joints: Sequence[int]) -> None:
        """Switch off PyBullet's default velocity motors so joints are free."""
        self.p.setJointMotorControlArray(self.uid, list(joints), pybullet.VELOCITY_CONTROL,
                                         forces=[0.0] * len(joints))

    def pd_control(self, joints: Sequence[int], targets: Sequence[float], kp: Sequence[float],
                   kd: Sequence[float], max_force: Sequence[float]) -> None:
        """Explicit PD law in the engine: tau = kp (q* - q) - kd qd, clipped to ``max_force``.
        One array call: each PD_CONTROL call is a plugin command of ~0.27 ms, whatever its size."""
        n = len(joints)
        if not (len(targets) == len(kp) == len(kd) == len(max_force) == n):
            raise ValueError("pd_control: one target, gain pair and force limit per joint")
        self.p.setJointMotorControlArray(self.uid, list(joints), pybullet.PD_CONTROL,
                                         targetPositions=[float(q) for q in targets], targetVelocities=[0.0] * n,
                                         positionGains=[float(g) for g in kp], velocityGains=[float(g) for g in kd],
                                         forces=[float(f) for f in max_force])

    def position_control(self, joints: Sequence[int], targets: Sequence[float], max_force: Sequence[float],
                         max_velocity: float | None = None) -> None:
        """PyBullet's constraint-based position motor (stable, force-limited)."""
        for j, q, f in zip(joints, targets, max_force, strict=True):
            kwargs = {} if max_velocity is None else {"maxVelocity": max_velocity}
            self.p.setJointMotorControl2(self.uid, j, pybullet.POSITION_CONTROL, targetPosition=q, force=f,
                                         **kwargs)

    def apply_force(self, link: int, force: Sequence[float], point: Sequence[float], local: bool = False) -> None:
        """An external force for the next step (PyBullet clears it after each step)."""
        self.p.applyExternalForce(self.uid, link, list(force), list(point),
                                  pybullet.LINK_FRAME if local else pybullet.WORLD_FRAME)

    def apply_torque(self, link: int, torque: Sequence[float], local: bool = False) -> None:
        # PyBullet only honours WORLD_FRAME for torques on multibody links; rotate ourselves.
        torque = np.asarray(torque, dtype=float)
        if local:
            orn = self.link_pose(link).orientation
            torque = np.asarray(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3) @ torque
        self.p.applyExternalTorque(self.uid, link, list(torque), pybullet.WORLD_FRAME)

    def aabb(self, link: int = -1) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.p.getAABB(self.uid, link)
        return np.asarray(lo), np.asarray(hi)


class Constraint:
    """A PyBullet constraint. Detaching sets its force to zero rather than removing it, so that
    ``restoreState`` (which cannot undo ``removeConstraint``) can bring it back."""

    def __init__(self, world: World, uid: int) -> None:
        self.world, self.uid = world, uid
        self.p = world.p
        self.max_force_N = 0.0

    def set_max_force(self, force_N: float) -> None:
        self.max_force_N = force_N
        self.p.changeConstraint(self.uid, maxForce=force_N)

    def move_raw(self, position: Sequence[float], orientation: Sequence[float]) -> None:
        """``move_child_frame`` from plain floats, bypassing BulletClient's per-call lookup (the
        stepping loop moves the flange target every physics step)."""
        pybullet.changeConstraint(self.uid, jointChildPivot=position, jointChildFrameOrientation=orientation,
                                  maxForce=self.max_force_N, physicsClientId=self.world.client_id)

    def move_child_frame(self, pose: Pose, max_force_N: float | None = None) -> None:
        pos, orn = pose.as_tuple()
        force = self.max_force_N if max_force_N is None else max_force_N
        self.p.changeConstraint(self.uid, jointChildPivot=pos, jointChildFrameOrientation=orn, maxForce=force)

    def reaction(self) -> np.ndarray:
        """The constraint's applied forces (PyBullet's getConstraintState)."""
        return np.asarray(self.p.getConstraintState(self.uid))
