"""Algorithm 1 of the paper: the harvesting loop, stage by stage.

    while mushrooms are detected:                                   harvest()
        depth images, point cloud, TSDF, poses <- scan              perception.perceive      (l. 2-4)
        grasp candidates <- grasp detector on the TSDF              grasping detector        (l. 5)
        target <- best grasp matched to the nearest mushroom        grasping.select_target   (l. 6)
        master sim <- scene from the estimates (Real2Sim)           real2sim                 (l. 7)
        waypoints <- MPPI uprooting plan in the master              planning.plan_uprooting  (l. 8)
        trajectory <- IK + RRT-Connect                              motion.pick_segments     (l. 9)
        execute in the "real world"                                 robot.RealWorld          (l. 10)

The robot knows only what it perceives. Its bookkeeping of attempts is by place: a detection
within ``SAME_PLACE_M`` (in x, y) of an earlier target is the same mushroom. Rule for failures: a
mushroom that is still standing after a pick is tried again on a later pass, up to
``harvest.max_attempts`` picks in all, planned against an S_y ``harvest.retry_yield_gain`` higher
for each pick there whose root held (a real robot sees that too: the cap did not come up); a
place whose pick could not be planned or executed (no IK, no collision-free path, the plan did
not detach it, the mushroom was lost on the way) counts as an attempt too; a place that has used
its attempts is skipped. The loop ends when no detection is left that is not skipped, or after
``harvest.max_picks`` picks.

Ground truth (which true mushroom a pick was aimed at, whether it reached the bin, the squeeze on
each cap, collateral) is read from the real world only to *judge* the run, never to plan it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, ConfigError
from .scene import Scene

SAME_PLACE_M = 0.015
TRUTH_MATCH_M = 0.03
VIDEO_PERIOD_S = 0.1


@dataclass
class Pick:
    """One attempt: what the robot saw and chose, what it planned, what happened."""

    index: int
    detections: int
    target_detection: int | None = None
    true_id: int | None = None           # the real mushroom it was aimed at (judging only)
    grasp: dict[str, Any] | None = None
    selection: dict[str, Any] | None = None
    plan: dict[str, Any] | None = None
    status: str = "planned"              # harvested | not detached | lost | unreachable | plan failed
    reason: str = ""
    detached: bool = False
    harvested: bool = False
    peak_grip_force_N: float = 0.0       # on the target's cap, the whole pick
    collateral_detached: list[int] = field(default_factory=list)
    collateral_during: dict[int, str] = field(default_factory=dict)   # the segment each was torn out in
    disturbed: list[int] = field(default_factory=list)
    grip_peaks_N: dict[int, float] = field(default_factory=dict)   # fingers on each true cap, the whole pick
    max_tracking_error_rad: float = 0.0
    segments_s: dict[str, float] = field(default_factory=dict)   # duration of each executed segment
    uproot_stretch: float = 1.0          # time stretch the arm's limits forced on the plan's uproot
    real_detach_s: float | None = None   # when the target's root failed, s after the uproot began
    times_s: dict[str, float] = field(default_factory=dict)
    robot_s: float = 0.0                 # simulated time the arm moved (s)
    files: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class HarvestResult:
    scene: Scene
    truth: Scene
    picks: list[Pick]
    mushrooms: list[dict[str, Any]]
    collateral_detached: int
    success_rate: float
    wall_s: float
    end_reason: str
    frames: list[np.ndarray] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        n = len(self.mushrooms)
        harvested = sum(m["harvested"] for m in self.mushrooms)
        bruised = sum(m["bruised"] for m in self.mushrooms)
        split: dict[str, float] = {}
        for p in self.picks:
            for k, v in p.times_s.items():
                split[k] = split.get(k, 0.0) + v
        per = {k: round(v / max(harvested, 1), 3) for k, v in split.items()}
        robot = sum(p.robot_s for p in self.picks)
        compute = sum(v for k, v in split.items() if k != "execute_wall")
        return {
            "mushrooms": self.mushrooms,
            "collateral_detached": self.collateral_detached,
            "success_rate": self.success_rate,
            "harvest_rate": harvested / n if n else 0.0,
            "bruise_rate": bruised / n if n else 0.0,
            "picks": len(self.picks),
            "harvested": harvested,
            "wall_s": self.wall_s,
            "end_reason": self.end_reason,
            "time_per_mushroom_s": {
                "computation": round(compute / max(harvested, 1), 3),
                "robot_motion": round(robot / max(harvested, 1), 3),
                "total": round((compute + robot) / max(harvested, 1), 3),
                "split": per,
            },
            "pick_log": [p.to_json() for p in self.picks],
        }


Progress = Callable[[str], None]


def _same_place(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.linalg.norm(np.asarray(a)[:2] - np.asarray(b)[:2]) < SAME_PLACE_M)


def harvest(scene: Scene, cfg: Config, seed: int = 0, out: Path | None = None, video: bool = False,
            progress: Progress | None = None, workers: int | None = None) -> HarvestResult:
    """Run Algorithm 1 on ``scene`` (its materials perturbed to the true ones) until done."""
    from .grasping import make_detector, select_target
    from .motion.pick import UprootPlan, grasp_yaw, pick_segments
    from .motion.rrt import seed_ompl
    from .perception import PerceptionConfig
    from .perception.camera import SimulatedDepthCamera
    from .perception.commands import perceive
    from .planning.planner import plan_uprooting
    from .planning.uproot import grasp_opening_m, grip_command_N, grip_point
    from .real2sim import hand_yaw, scene_from_detections
    from .robot.world import ExecutionLog, RealWorld, perturb_materials
    from .sim.arm import ArmModel, UnreachableError
    from .sim.render import OrbitCamera

    wall0 = time.perf_counter()
    h = cfg.harvest
    note = progress or (lambda _msg: None)
    truth = perturb_materials(scene, cfg, seed)
    pcfg = PerceptionConfig()
    detector = make_detector(h.detector, cfg=cfg)
    seed_ompl(seed)
    picks: list[Pick] = []
    tried: list[tuple[np.ndarray, int]] = []    # (place, attempts)
    held_at: dict[int, int] = {}                 # place index -> picks there whose root held
    frames: list[np.ndarray] = []
    n_workers = cfg.mppi.workers if workers is None else workers
    end_reason = "attempt limit reached"
    camera_view = OrbitCamera((-0.2, 0.0, 0.22), distance=1.35, yaw_deg=50.0, pitch_deg=-28.0, width=480, height=360)
    with RealWorld(truth, cfg) as world:
        camera = SimulatedDepthCamera(world.sim, pcfg, seed=np.random.SeedSequence([seed, 11]))
        last_frame = [-1.0]

        def frame() -> None:
            if video and world.sim.time_s - last_frame[0] >= VIDEO_PERIOD_S - 1e-9:
                frames.append(camera_view.rgb(world.world))
                last_frame[0] = world.sim.time_s

        frame()
        while len(picks) < h.max_picks:
            k = len(picks)
            # lines 2-4: scan, fuse, estimate
            note(f"pick {k + 1}: scanning")
            t0 = time.perf_counter()
            scan = perceive(camera, scene.bed, pcfg, seed=seed * 1000 + k, views=h.scan_views)
            t_scan = time.perf_counter() - t0
            keep = [i for i, d in enumerate(scan.detections)
                    if not any(_same_place(d.apex, place) and n >= h.max_attempts for place, n in tried)]
            if not keep:
                end_reason = "no mushroom left to pick" if not scan.detections else "only skipped mushrooms left"
                break
            dets = [scan.detections[i] for i in keep]
            pick = Pick(index=k, detections=len(dets))
            picks.append(pick)
            pick.times_s["scan"] = t_scan
            if out is not None:
                pick.files.update(_write_scan(out / f"pick_{k + 1:02d}", scan, dets))
            # lines 5-6: grasps, target
            t0 = time.perf_counter()
            grasps = detector.detect(scan.fusion, dets)
            selection = select_target(grasps, dets)
            pick.times_s["grasp"] = time.perf_counter() - t0
            if selection is None:
                pick.status, pick.reason = "no grasp", "no grasp candidate matched a detected mushroom"
                picks.pop()
                end_reason = "no grasp found for the remaining mushrooms"
                break
            target = dets[selection.mushroom_index]
            pick.target_detection = keep[selection.mushroom_index]
            pick.grasp = selection.grasp.to_dict()
            pick.selection = selection.to_dict()
            place = next((i for i, (p, _) in enumerate(tried) if _same_place(p, target.apex)), None)
            if place is None:
                place = len(tried)
                tried.append((np.asarray(target.apex), 1))
            else:
                tried[place] = (tried[place][0], tried[place][1] + 1)
            held = held_at.get(place, 0)
            pick.true_id = _truth_of(world, target.apex)
            if out is not None:
                pick.files.update(_write_grasps(out / f"pick_{k + 1:02d}", scan, dets, grasps, selection))
            # line 7: Real2Sim, with the yaw the arm can take nearest the grasp's (motion.pick.grasp_yaw)
            yaw = hand_yaw(selection.grasp.orientation)
            master = scene_from_detections(dets, scene.bed, selection.mushroom_index, yaw)
            spec = master.mushrooms[selection.mushroom_index]
            # one model of the perceived cell for the yaw and the motion (the target's yaw about its
            # own axis does not change its collision cylinder)
            with ArmModel(cfg, world.base, scene.bed, master.mushrooms) as model:
                try:
                    yaw = grasp_yaw(model, grip_point(spec), yaw, world.arm.q(), grasp_opening_m(spec), spec.id,
                                    h.approach_height_m)
                except UnreachableError as exc:
                    pick.status, pick.reason = "unreachable", str(exc)
                    continue
                master = fragile_neighbours(scene_from_detections(dets, scene.bed, selection.mushroom_index, yaw),
                                            selection.mushroom_index, cfg)
                target_spec = master.mushrooms[selection.mushroom_index]
                # line 8: MPPI
                note(f"pick {k + 1}: planning the uprooting of detection {pick.target_detection}")
                t0 = time.perf_counter()
                try:
                    plan = plan_uprooting(master, selection.mushroom_index, planning_config(cfg, held),
                                          seed=seed * 1000 + k, workers=n_workers)
                except ConfigError as exc:
                    pick.times_s["plan"] = time.perf_counter() - t0
                    pick.status, pick.reason = "plan failed", str(exc)
                    continue
                pick.times_s["plan"] = time.perf_counter() - t0
                pick.plan = {k2: v for k2, v in plan.to_json().items() if k2 != "timing_s"}
                if out is not None:
                    from .planning.commands import write_plan

                    write_plan(plan, out / f"pick_{k + 1:02d}", video=False)
                    pick.files["plan"] = f"pick_{k + 1:02d}/plan.png"
                if not plan.detached:
                    pick.status, pick.reason = "plan failed", "the plan did not detach the mushroom in the master"
                    continue
                # line 9: IK + RRT-Connect
                note(f"pick {k + 1}: arm motion")
                t0 = time.perf_counter()
                uproot = UprootPlan(
                    waypoints=plan.waypoints, grip_t_s=np.asarray(plan.log.t_s[:-1]),
                    grip_N=grip_command_N(np.asarray(plan.log.actions)[:, 6], cfg),
                    opening_m=grasp_opening_m(target_spec), initial_grip_N=plan.initial_grip_N,
                    duration_s=float(plan.log.t_s[-1]))
                try:
                    segments = pick_segments(model, world.arm.q(), uproot, target_spec, cfg,
                                             [s for s in master.mushrooms if s.id != selection.mushroom_index])
                except UnreachableError as exc:
                    pick.times_s["motion"] = time.perf_counter() - t0
                    pick.status, pick.reason = "unreachable", str(exc)
                    continue
            pick.times_s["motion"] = time.perf_counter() - t0
            # line 10: execute in the real world
            note(f"pick {k + 1}: executing")
            t0 = time.perf_counter()
            log = ExecutionLog()
            attached_before = {m.spec.id: m.attached for m in world.sim.mushrooms}
            marks: list[tuple[str, float]] = []
            for seg in segments:
                marks.append((seg.name, world.sim.time_s))
                if seg.open_to_m is not None:
                    world.gripper.open(seg.open_to_m)
                world.run(seg.t, seg.q, seg.qd, seg.grip_N, log, frame, watch=pick.true_id)
                if seg.hold_s > 0:
                    world.settle(seg.hold_s, log, frame)
            pick.times_s["execute_wall"] = time.perf_counter() - t0
            pick.segments_s = {seg.name: round(seg.duration_s, 3) for seg in segments}
            pick.uproot_stretch = next((seg.notes.get("time_stretch", 1.0) for seg in segments
                                        if seg.name == "uproot"), 1.0)
            if pick.true_id is not None:
                fail = world.sim.failures[world.sim.mushrooms.index(world.sim.mushroom(pick.true_id))]
                if fail is not None and attached_before.get(pick.true_id, False):   # not a loose one's old failure
                    pick.real_detach_s = round(fail.time_s - dict(marks)["uproot"], 4)
            pick.robot_s = log.sim_s
            _judge(world, pick, log, attached_before, cfg)
            if pick.status == "not detached":   # seen by a real robot too: the cap did not come up
                held_at[place] = held + 1
            for i in pick.collateral_detached:
                when = log.detach_time_s.get(i, 0.0)
                pick.collateral_during[i] = next((name for name, t in reversed(marks) if t <= when), "?")
            if out is not None and log.grip_trace:
                from .report.harvest import plot_pick

                folder = out / f"pick_{k + 1:02d}"
                plot_pick(log.grip_trace, marks, uproot, pick.uproot_stretch, cfg.gripper.f_safe_N, pick.status,
                          folder / "outcome.png")
                pick.files["outcome"] = f"{folder.name}/outcome.png"
            note(f"pick {k + 1}: {pick.status}")
        # the run's verdict, per true mushroom
        mushrooms = []
        f_safe = cfg.gripper.f_safe_N
        peak: dict[int, float] = {}
        for p in picks:
            for mid, f in p.grip_peaks_N.items():
                peak[mid] = max(peak.get(mid, 0.0), f)
        torn = set().union(*(p.collateral_detached for p in picks))
        for spec in truth.mushrooms:
            f = peak.get(spec.id, 0.0)
            mushrooms.append({"id": spec.id, "harvested": world.in_bin(spec.id), "peak_grip_force_N": round(f, 4),
                              "bruised": bool(f > f_safe),
                              "attempts": sum(1 for p in picks if p.true_id == spec.id),
                              "collateral": spec.id in torn})
        collateral = len(torn)
    ok = sum(1 for m in mushrooms if m["harvested"] and not m["bruised"])
    return HarvestResult(scene, truth, picks, mushrooms, collateral, ok / len(mushrooms) if mushrooms else 0.0,
                         time.perf_counter() - wall0, end_reason, frames)


def planning_config(cfg: Config, held: int = 0) -> Config:
    """The master's configuration: the target planned against a root stronger than any the spread
    draws (``harvest.plan_yield_factor`` = 1.5, more than the spread's 1.2 because softer roots
    also held plans made for the identified S_y), a stronger one again for each earlier pick at
    this place whose root held (``retry_yield_gain``), and the most slippery cap
    (``- friction_spread``): a plan that tears that root out and holds that cap on the way up
    should do so for the mushrooms the spread draws."""
    from .robot.world import MIN_CAP_FRICTION

    h = cfg.harvest
    factor = h.plan_yield_factor * h.retry_yield_gain ** held
    return cfg.replace(mushroom={
        "yield_stress_Pa": cfg.mushroom.yield_stress_Pa * factor,
        "cap_lateral_friction": max(MIN_CAP_FRICTION, cfg.mushroom.cap_lateral_friction - h.friction_spread)})


def fragile_neighbours(master: Scene, target_id: int, cfg: Config) -> Scene:
    """The master's neighbours as the most fragile roots the identified spread allows: the lowest
    S_y, ``S_y (1 - yield_spread)``, and the highest E, ``E (1 + stiffness_spread)`` (a cap pushed
    aside by a given distance loads a stiffer root more, eq. 1). The target is planned against
    the *strongest* root (``planning_config``); its neighbours are what a plan must not tear out, so
    the master holds them to the opposite bound. Set on each neighbour, these two are not touched by
    ``planning_config``, which lowers every cap's friction."""
    from dataclasses import replace

    h, m = cfg.harvest, cfg.mushroom
    weak = {"yield_stress_Pa": m.yield_stress_Pa * (1.0 - h.yield_spread),
            "young_modulus_Pa": m.young_modulus_Pa * (1.0 + h.stiffness_spread)}
    specs = tuple(spec if spec.id == target_id else replace(spec, material={**spec.material, **weak})
                  for spec in master.mushrooms)
    return replace(master, mushrooms=specs)


def _truth_of(world: Any, apex: np.ndarray) -> int | None:
    """The true mushroom nearest a detected apex (judging only): a standing one, or one lying
    loose in the bed (its root failed on an earlier pick but it fell from the hand), which the
    camera sees and a later pick may put in the bin; never one already in the bin."""
    best, best_d = None, TRUTH_MATCH_M
    for m in world.sim.mushrooms:
        if not m.attached and world.in_bin(m.spec.id):
            continue
        d = float(np.linalg.norm(m.apex() - np.asarray(apex)))
        if d < best_d:
            best, best_d = m.spec.id, d
    return best


def _judge(world: Any, pick: Pick, log: Any, attached_before: dict[int, bool], cfg: Config) -> None:
    tid = pick.true_id
    pick.grip_peaks_N = {i: round(f, 4) for i, f in log.peak_grip_N.items()}
    pick.max_tracking_error_rad = log.max_tracking_error_rad
    if tid is None:
        pick.status, pick.reason = "no mushroom there", "the target detection matched no mushroom in the bed"
        return
    pick.detached = not world.attached(tid)
    pick.harvested = world.in_bin(tid)
    pick.peak_grip_force_N = round(log.peak_grip_N.get(tid, 0.0), 4)
    pick.collateral_detached = [i for i in log.detached if i != tid and attached_before.get(i, False)]
    pick.disturbed = [m.spec.id for m in world.sim.mushrooms
                      if m.spec.id != tid and m.attached and world.apex_shift_mm(m.spec.id) > cfg.harvest.disturbed_mm]
    loose = not attached_before.get(tid, True)
    if pick.harvested:
        pick.status = "harvested"
        if loose:
            pick.reason = "it was lying loose: its root had failed on an earlier pick"
    elif loose:
        pick.status, pick.reason = "lost", "it was lying loose (its root had failed earlier) and did not reach the bin"
    elif pick.detached:
        pick.status, pick.reason = "lost", "the root failed but the mushroom did not reach the bin"
    else:
        pick.status, pick.reason = "not detached", "the root held in the real world"
    if pick.peak_grip_force_N > cfg.gripper.f_safe_N:
        pick.reason = (pick.reason + "; " if pick.reason else "") + \
            f"bruised: {pick.peak_grip_force_N:.2f} N > f_safe {cfg.gripper.f_safe_N} N"


def _write_scan(folder: Path, scan: Any, dets: list) -> dict[str, str]:
    from .perception.plot import plot_detections

    folder.mkdir(parents=True, exist_ok=True)
    plot_detections(scan.fusion.points, dets, folder / "scan.png")
    return {"scan": f"{folder.name}/scan.png"}


def _write_grasps(folder: Path, scan: Any, dets: list, grasps: list, selection: Any) -> dict[str, str]:
    import json

    folder.mkdir(parents=True, exist_ok=True)
    data = {"grasps": [g.to_dict() for g in grasps],
            "target": {"mushroom_index": selection.mushroom_index, "grasp_index": selection.grasp_index},
            "selection": selection.to_dict()}
    (folder / "grasps.json").write_text(json.dumps(data, indent=2, default=float))
    from .grasping.plot import plot_grasps

    plot_grasps(scan.fusion.points, dets, grasps, folder / "grasps.png",
                target=(selection.mushroom_index, selection.grasp_index), title="grasps and the chosen target")
    return {"grasps": f"{folder.name}/grasps.png"}
