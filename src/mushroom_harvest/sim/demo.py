"""A scripted interaction that shows the mushroom model at work (``mushroom-harvest sim``).

The motion is scripted on purpose: it is a demonstration of the *simulation*, not a plan. The
gripper descends over the target cap, closes with 80% of the safe force f_safe, pulls gently, then
rotates about the root (a bend) until the root fails, and lifts the freed mushroom away. With the
default, realistic cap friction (0.3) the gentle pull alone cannot uproot the mushroom; the bend
does, at a far lower force: the mechanics behind the paper's AB test.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import load_config
from ..hand import top_down
from ..mushroom.geometry import margin_height
from ..scene import Scene, load_scene, single_mushroom_scene
from .bullet import Pose
from .render import OrbitCamera
from .world import BedSim


@dataclass
class DemoLog:
    """Per control step: time, phase, Von Mises stress, total grip force, tilt, apex lift."""

    t_s: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    von_mises_Pa: list[float] = field(default_factory=list)
    grip_N: list[float] = field(default_factory=list)
    tilt_deg: list[float] = field(default_factory=list)
    lift_mm: list[float] = field(default_factory=list)


@dataclass
class DemoResult:
    target_id: int
    detached: bool
    detach_time_s: float | None
    tilt_at_detach_deg: float | None
    peak_grip_force_N: float
    yield_stress_Pa: float
    f_safe_N: float
    steps_per_s: float
    log: DemoLog
    video: str | None
    frames: list = field(default_factory=list)   # RGB frames when a video was asked for
    fps: float = 0.0

    def summary(self) -> str:
        if self.detached:
            how = f"detached at t = {self.detach_time_s:.2f} s, tilt {self.tilt_at_detach_deg:.1f} deg"
        else:
            how = "not detached"
        return (f"mushroom {self.target_id}: {how}; peak grip force {self.peak_grip_force_N:.2f} N "
                f"(f_safe {self.f_safe_N} N); {self.steps_per_s:,.0f} physics steps/s"
                + (f"; video {self.video}" if self.video else ""))


def _nearest_centre(scene: Scene) -> int:
    return min(scene.mushrooms, key=lambda m: float(np.linalg.norm(m.position[:2]))).id


def _rotate_about(pose: Pose, pivot: np.ndarray, rot: Rotation) -> Pose:
    pos = pivot + rot.apply(pose.position - pivot)
    return Pose(pos, (rot * Rotation.from_quat(pose.orientation)).as_quat())


def run_scripted_demo(config_path: str | None, scene_path: str | None, target: int | None,
                      friction: float | None, video: str | None, plot: str | None,
                      frame_every: int = 2) -> DemoResult:
    """The scripted interaction; the caller writes ``result.frames`` to ``video`` and the plot
    (``report``), so that the engine package depends on no report code."""
    cfg = load_config(config_path)
    if friction is not None:
        cfg = cfg.replace(mushroom={"cap_lateral_friction": friction})
    scene = load_scene(scene_path) if scene_path else single_mushroom_scene()
    target_id = _nearest_centre(scene) if target is None else scene.by_id(target).id
    sim = BedSim(scene, cfg)
    m = sim.mushroom(target_id)
    spec = m.spec
    # Grip the cap's margin band (its widest section), fingers across the cap.
    grip_point = spec.cap_base_centre + spec.axis * (margin_height(spec.cap_height) / 2.0)
    yaw = float(Rotation.from_quat(spec.orientation).as_euler("xyz")[2])
    grasp = top_down(grip_point, yaw)
    above = Pose(grasp.position + np.array([0.0, 0.0, 0.06]), grasp.orientation)
    gripper = sim.add_gripper(above)
    cam = OrbitCamera(spec.cap_base_centre + np.array([0.0, 0.0, 0.02]), distance=0.32, yaw_deg=50.0, pitch_deg=-18.0)
    frames: list[np.ndarray] = []
    log = DemoLog()
    apex0 = m.apex()
    f_safe = cfg.gripper.f_safe_N
    dt = cfg.sim.control_dt_s
    bend_axis = Rotation.from_quat(grasp.orientation).apply([1.0, 0.0, 0.0])  # across the fingers
    pivot = np.asarray(spec.position)

    def phase_steps(name: str, seconds: float, motion: Callable[[float], Pose] | None) -> None:
        n = round(seconds / dt)
        for k in range(n):
            step = sim.step_control(None if motion is None else motion((k + 1) / n))
            log.t_s.append(sim.time_s)
            log.phase.append(name)
            log.von_mises_Pa.append(float(step.von_mises_Pa[scene.mushrooms.index(spec)]))
            log.grip_N.append(float(sim.grip_forces(target_id).sum()))
            log.tilt_deg.append(m.tilt_deg())
            log.lift_mm.append(float((m.apex() - apex0)[2] * 1e3))
            if video and len(log.t_s) % frame_every == 0:
                frames.append(cam.rgb(sim.world))

    wall = time.perf_counter()
    phase_steps("settle", 0.1, None)
    phase_steps("approach", 0.6, lambda s: Pose(above.position + s * (grasp.position - above.position),
                                                grasp.orientation))
    gripper.close(0.8 * f_safe)  # a margin below f_safe for the transients of the motion
    phase_steps("close", 0.4, None)
    pulled = Pose(grasp.position + np.array([0.0, 0.0, 0.003]), grasp.orientation)
    phase_steps("pull", 0.4, lambda s: Pose(grasp.position + s * (pulled.position - grasp.position),
                                            grasp.orientation))
    phase_steps("bend", 1.0, lambda s: _rotate_about(pulled, pivot, Rotation.from_rotvec(
        bend_axis * np.radians(30.0) * s)))
    bent = _rotate_about(pulled, pivot, Rotation.from_rotvec(bend_axis * np.radians(30.0)))
    phase_steps("lift", 1.0, lambda s: Pose(bent.position + np.array([0.0, 0.0, 0.06 * s]), bent.orientation))
    wall = time.perf_counter() - wall
    steps = len(log.t_s) * sim.steps_per_control
    idx = scene.mushrooms.index(spec)
    detach_t = sim.detach_time_s[idx]
    tilt_at = None
    if detach_t is not None:
        k = int(np.searchsorted(np.asarray(log.t_s), detach_t - 1e-9))
        tilt_at = log.tilt_deg[min(k, len(log.tilt_deg) - 1)]
    result = DemoResult(target_id, detach_t is not None, detach_t, tilt_at, max(log.grip_N),
                        m.material.yield_stress_Pa, f_safe, steps / wall if wall > 0 else 0.0, log,
                        video, frames if video else [], 1.0 / (dt * frame_every))
    sim.close()
    return result
