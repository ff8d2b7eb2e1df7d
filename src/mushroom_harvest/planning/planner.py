"""The offline uprooting planner (paper section III-B, Fig. 6): MPPI in a master simulation.

The master simulation starts with the gripper closed on the target cap. Every control step MPPI
updates its plan through ``UprootEnv`` (K rollouts of T steps from the master's state, spread
over worker processes), the master executes the first action, and the loop repeats until the
freed mushroom reaches the goal of C_dist (within ``goal_tolerance_m``) or the time limit. The
master's trajectory is the plan; its waypoints are extracted automatically.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import Config, ConfigError
from ..mushroom.model import classify_motion
from ..scene import Scene
from ..task import (
    CAP,
    HAND_QUAT,
    QUANTITY_NAMES,
    TCP,
    CostTerms,
    Q,
    UprootEnv,
    initial_plan,
    picking_cost,
    planning_scene,
    resolve_workers,
)
from .mppi import MPPI, MppiSettings, shift_plan
from .waypoints import Waypoint, extract_waypoints

#: The physics engines the planner can plan in (``--engine``).
ENGINES: tuple[str, ...] = ("mujoco", "pybullet")

#: progress(step, total_steps, executed step cost, von Mises stress (Pa), detached)
Progress = Callable[[int, int, float, float, bool], None]

#: At most this many of an update's K rollouts are kept when ``record_samples`` is on.
MAX_RECORDED_SAMPLES = 16


@dataclass(frozen=True)
class RolloutSamples:
    """Some of one MPPI update's rollouts, as the master's TCP would have moved along them (kept
    with ``PlanOptions.record_samples``, for a 3D view of what the planner weighed)."""

    t_s: float            # the update's master time, from the plan's start (s)
    tcp: np.ndarray       # (k, T + 1, 3) TCP path of each kept sample, the master's TCP first (m)
    cost: np.ndarray      # (k,) their discounted total costs S (what MPPI ranks; env.last_terms' total)
    index: np.ndarray     # (k,) their indices among the update's K samples
    best: int             # the row of the lowest-cost sample of the update (always kept)


def sample_record(t_s: float, start_tcp: np.ndarray, quantities: np.ndarray, costs: np.ndarray, best_index: int,
                  limit: int = MAX_RECORDED_SAMPLES) -> RolloutSamples:
    """``limit`` of an update's rollouts (quantities (K, T, Q), costs (K,)): evenly spread over
    the K samples (the zero-noise mean, sample 0, among them) and the lowest-cost one."""
    K = len(costs)
    spread = np.linspace(0, K - 1, min(K, max(limit - 1, 1))).round().astype(int)
    keep = np.unique(np.append(spread, best_index))
    paths = np.asarray(quantities)[keep][:, :, TCP]
    start = np.broadcast_to(np.asarray(start_tcp, dtype=float), (len(keep), 1, 3))
    tcp = np.concatenate([start, paths], axis=1).astype(np.float32)
    return RolloutSamples(float(t_s), tcp, np.asarray(costs, dtype=float)[keep], keep,
                          int(np.flatnonzero(keep == best_index)[0]))


@dataclass
class PlanLog:
    """The master's trajectory: one row per control step, the start state first; ``samples``
    holds one ``RolloutSamples`` per MPPI update when they are recorded (else stays empty)."""

    t_s: list[float] = field(default_factory=list)
    quantities: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    best_cost: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    frame_t_s: list[float] = field(default_factory=list)
    samples: list[RolloutSamples] = field(default_factory=list)

    def array(self) -> np.ndarray:
        return np.asarray(self.quantities)


@dataclass
class PlanResult:
    detached: bool
    detach_time_s: float | None
    tilt_at_detach_deg: float | None
    lift_at_detach_mm: float | None
    peak_grip_force_N: float
    stress_at_detach: dict[str, float] | None
    motion: str | None
    planning_wall_s: float
    sim_time_s: float
    samples: int
    horizon: int
    seed: int
    friction: float
    workers: int
    waypoints: list[Waypoint]
    timing: dict[str, float]
    log: PlanLog
    terms: CostTerms
    yield_stress_Pa: float
    f_safe_N: float
    reached_goal: bool
    updates: int
    bed_apex_z: float  # the target's apex height in the bed, the reference of every "lift"
    initial_grip_N: float  # the squeeze the master started closed with (``start_grip_N``)
    engine: str = "pybullet"

    def to_json(self) -> dict[str, Any]:
        return {
            "detached": self.detached, "detach_time_s": self.detach_time_s,
            "tilt_at_detach_deg": self.tilt_at_detach_deg, "lift_at_detach_mm": self.lift_at_detach_mm,
            "peak_grip_force_N": self.peak_grip_force_N, "initial_grip_N": self.initial_grip_N,
            "stress_at_detach": self.stress_at_detach,
            "motion": self.motion, "reached_goal": self.reached_goal,
            "planning_wall_s": self.planning_wall_s, "sim_time_s": self.sim_time_s,
            "real_time_factor": self.sim_time_s / self.planning_wall_s if self.planning_wall_s > 0 else None,
            "engine": self.engine, "samples": self.samples, "horizon": self.horizon, "seed": self.seed,
            "cap_friction": self.friction,
            "workers": self.workers, "updates": self.updates, "timing_s": self.timing,
            "waypoints": [w.as_dict() for w in self.waypoints],
        }


def plan_uprooting(scene: Scene, target_id: int, cfg: Config, seed: int = 0, workers: int = 0,
                   progress: Progress | None = None, video_every: int = 0, run_full: bool = False,
                   camera: Any = None, stop_after_detach_s: float | None = None,
                   engine: str | None = None, record_samples: bool = False) -> PlanResult:
    """Plan the uprooting of ``target_id``; ``run_full`` carries on to the time limit after the
    goal is reached (for benchmarks); ``video_every`` > 0 renders the master every n steps;
    ``stop_after_detach_s`` ends the plan that long after the root failed, before the goal (the
    harvesting loop lifts the freed mushroom with a motion of its own). ``engine`` is the physics
    engine of the master and its rollouts (``ENGINES``): PyBullet's rollouts run in ``workers``
    processes, MuJoCo's in as many threads of one batched C rollout; None: ``mppi.engine``.
    ``record_samples`` keeps some of every update's rollouts in ``log.samples`` (``RolloutSamples``)."""
    wall0 = time.perf_counter()
    engine = cfg.mppi.engine if engine is None else engine
    nworkers = resolve_workers(workers)
    sub = planning_scene(scene, target_id)
    master = make_master(engine, sub, target_id, cfg, nworkers)
    if video_every and engine != "pybullet":
        master.close()
        raise ConfigError(f"--video renders the PyBullet master: add --engine pybullet (planning in {engine}, "
                          "plan without --video)")
    opts = PlanOptions(seed=seed, workers=nworkers, progress=progress, video_every=video_every, camera=camera,
                       run_full=run_full, stop_after_detach_s=stop_after_detach_s, record_samples=record_samples)
    try:
        return _plan(master, sub, target_id, cfg, opts, wall0)
    finally:
        master.close()


def make_master(engine: str, scene: Scene, target_id: int, cfg: Config, workers: int) -> Any:
    """The master simulation of the uprooting task in ``engine`` (each engine imported only here)."""
    if engine == "pybullet":
        from .uproot import UprootSim

        return UprootSim(scene, target_id, cfg)
    if engine == "mujoco":
        from ..mjsim.uproot import MjUprootSim

        return MjUprootSim(scene, target_id, cfg, threads=workers)
    raise ConfigError(f"--engine = {engine!r}: must be one of {', '.join(ENGINES)}")


def after_detach(mppi: MPPI, cfg: Config, seed: int, executed: np.ndarray) -> MPPI:
    """The planner once the root has failed: ``mppi.samples_after_detach`` samples over
    ``mppi.horizon_after_detach`` steps (0: unchanged), warm-started from the current plan.

    Before the failure the search decides *how* the root gives way (pull or bend) and needs the
    paper's 60 x 20; after it, the task is to lift a held cap to the goal, which half the samples
    do as well (README, "The uprooting planner") at half the rollouts."""
    m = cfg.mppi
    samples, horizon = m.samples_after_detach or m.samples, m.horizon_after_detach or m.horizon
    if (samples, horizon) == (mppi.settings.samples, mppi.settings.horizon):
        return mppi
    plan = shift_plan(mppi.plan)
    if horizon > len(plan):
        plan = np.vstack([plan, np.repeat(plan[-1:], horizon - len(plan), axis=0)])
    settings = MppiSettings.from_config(m, samples=samples, horizon=horizon)
    new = MPPI(settings, seed=seed + 1, initial_plan=plan[:horizon])
    new.previous_action = np.asarray(executed, dtype=float).copy()
    return new


@dataclass(frozen=True)
class PlanOptions:
    """How one plan runs, beside the scene and the configuration (``plan_uprooting``'s keywords)."""

    seed: int = 0
    workers: int = 1                        # resolved: PyBullet processes or MuJoCo threads
    progress: Progress | None = None
    video_every: int = 0                    # render the master every n steps (0: no video)
    camera: Any = None                      # the renderer of those frames
    run_full: bool = False                  # carry on to the time limit after the goal
    stop_after_detach_s: float | None = None
    record_samples: bool = False            # keep some of each update's rollouts (PlanLog.samples)


def _plan(master: Any, sub: Scene, target_id: int, cfg: Config, opts: PlanOptions, wall0: float) -> PlanResult:
    """The master loop: close on the cap, then update MPPI and execute its first action each
    control step until the goal, the stop after detachment, or the time limit."""
    master.close_on_cap()
    if not master.attached:
        raise ConfigError(f"mushroom {target_id} came free while the gripper closed on it "
                          f"({master.start_grip_N:.2f} N): check its material values")
    t_start = master.time_s
    pool = None
    if opts.workers > 1 and master.engine == "pybullet":
        from .uproot import WorkerPool

        pool = WorkerPool(sub, target_id, cfg, opts.workers)
    env = UprootEnv(master, pool)
    mppi = MPPI(MppiSettings.from_config(cfg.mppi), seed=opts.seed,
                initial_plan=initial_plan(cfg, master.start_grip_N))
    log = PlanLog()
    log.t_s.append(0.0)
    log.quantities.append(master.quantities())
    steps = round(cfg.mppi.time_limit_s / cfg.sim.control_dt_s)
    planner_s, reached, narrowed = 0.0, False, False

    def frame() -> None:
        if opts.camera is not None:
            log.frames.append(opts.camera.rgb(master.sim.world))
            log.frame_t_s.append(master.time_s - t_start)

    if opts.video_every:
        frame()
    try:
        for k in range(steps):
            result = mppi.update(env)
            planner_s += result.stats.arithmetic_s + result.stats.sample_s
            if opts.record_samples and env.last_quantities is not None:
                log.samples.append(sample_record(log.t_s[-1], log.quantities[-1][TCP], env.last_quantities,
                                                 result.costs, result.stats.best_index))
            q = master.apply(result.action)
            if q[Q["attached"]] < 0.5 and not narrowed:
                mppi, narrowed = after_detach(mppi, cfg, opts.seed, result.action), True
            if pool is not None:
                pool.record(result.action, q)
            log.t_s.append(master.time_s - t_start)
            log.quantities.append(q)
            log.actions.append(result.action)
            log.best_cost.append(result.stats.cost_min)
            if opts.video_every and (k + 1) % opts.video_every == 0:
                frame()
            attached = q[Q["attached"]] > 0.5
            if opts.progress is not None:
                c = picking_cost(q[None, None], master.goal, cfg, master.yield_stress_Pa).total
                opts.progress(k + 1, steps, float(c[0, 0]), float(q[Q["von_mises_Pa"]]), not attached)
            if not attached and np.linalg.norm(master.goal - q[CAP]) < cfg.cost.goal_tolerance_m:
                reached = True
                if not opts.run_full:
                    break
            if _stopped_after_detach(master, opts.stop_after_detach_s):
                break
    finally:
        if pool is not None:
            pool.close()
    timing = {"total": time.perf_counter() - wall0, **env.times.split(), "planner": planner_s}
    return _result(master, cfg, opts, log, t_start, reached, timing, env.times.updates)


def _stopped_after_detach(master: Any, after_s: float | None) -> bool:
    fail = master.failure
    return after_s is not None and fail is not None and master.time_s - fail.time_s >= after_s - 1e-9


def _result(master: Any, cfg: Config, opts: PlanOptions, log: PlanLog, t_start: float, reached: bool,
            timing: dict[str, float], updates: int) -> PlanResult:
    """The plan as a value: the failure and its classification, the waypoints, the timings."""
    qa = log.array()
    fail = master.failure
    detach_t = None if fail is None else fail.time_s - t_start
    keep: dict[int, str] = {0: "contact"}
    if detach_t is not None:  # the first logged pose after the failing physics step
        keep[int(np.argmax(qa[:, Q["attached"]] < 0.5))] = "detach"
    waypoints = extract_waypoints(np.asarray(log.t_s), qa[:, TCP], qa[:, HAND_QUAT], keep)
    stress = None if fail is None else {"axial_Pa": fail.axial_Pa, "bending_Pa": fail.bending_Pa,
                                        "torsion_Pa": fail.torsion_Pa}
    motion = None if fail is None else classify_motion(fail.axial_Pa, fail.bending_Pa, fail.torsion_Pa)
    return PlanResult(
        detached=fail is not None, detach_time_s=detach_t,
        tilt_at_detach_deg=None if fail is None else fail.tilt_deg,
        lift_at_detach_mm=None if fail is None else fail.apex_rise_m * 1e3,
        peak_grip_force_N=float(qa[:, Q["grip_N"]].max()), stress_at_detach=stress, motion=motion,
        planning_wall_s=timing["total"], sim_time_s=float(log.t_s[-1]), samples=cfg.mppi.samples,
        horizon=cfg.mppi.horizon, seed=opts.seed, friction=master.cap_friction,
        workers=opts.workers, waypoints=waypoints, timing=timing, log=log,
        terms=picking_cost(qa, master.goal, cfg, master.yield_stress_Pa),
        yield_stress_Pa=master.yield_stress_Pa, f_safe_N=cfg.gripper.f_safe_N,
        reached_goal=reached, updates=updates, bed_apex_z=float(master.bed_apex_z),
        initial_grip_N=master.start_grip_N, engine=master.engine)


__all__ = ["ENGINES", "QUANTITY_NAMES", "PlanLog", "PlanOptions", "PlanResult", "RolloutSamples", "plan_uprooting"]
