"""Algorithm 1 of the paper: the harvesting loop, stage by stage.

    while mushrooms are detected:                                   harvest()
        depth images, point cloud, TSDF, poses <- scan              HarvestLoop.perceive     (l. 2-4)
        grasp candidates <- grasp detector on the TSDF              HarvestLoop.choose       (l. 5)
        target <- best grasp matched to the nearest mushroom          (grasping.select_target) (l. 6)
        master sim <- scene from the estimates (Real2Sim)           HarvestLoop.plan         (l. 7)
        waypoints <- MPPI uprooting plan in the master                (planning.plan_uprooting) (l. 8)
        trajectory <- IK + RRT-Connect                                (motion.pick_segments)  (l. 9)
        execute in the "real world"                                 HarvestLoop.execute      (l. 10)
        judge the pick (ground truth, never used to plan)           HarvestLoop.judge

``RunRecorder`` owns the run folder's files (each pick's scan, grasps, plan and outcome).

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
from .task import grasp_opening_m, grip_command_N, grip_point

SAME_PLACE_M = 0.015
TRUTH_MATCH_M = 0.03
VIDEO_PERIOD_S = 0.1
#: The video's camera: (look-at point (m), distance (m), yaw, pitch (deg)); the bed, the Panda beside it
#: (``harvest.arm_base_x_m`` = -0.55) and the bin (``drop_x_m``, ``drop_y_m``) all in one frame.
VIDEO_VIEW = ((-0.2, 0.0, 0.22), 1.35, 50.0, -28.0)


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
    wall0 = time.perf_counter()
    end_reason = "attempt limit reached"
    with HarvestLoop(scene, cfg, seed, RunRecorder(out), progress, workers, video) as loop:
        while len(loop.picks) < cfg.harvest.max_picks:
            scan, keep, t_scan = loop.perceive()                      # lines 2-4: scan, fuse, estimate
            if not keep:
                end_reason = "no mushroom left to pick" if not scan.detections else "only skipped mushrooms left"
                break
            pick = loop.start_pick(scan, keep, t_scan)
            choice = loop.choose(pick, scan, keep)                    # lines 5-6: grasps, target
            if choice is None:
                end_reason = "no grasp found for the remaining mushrooms"
                break
            motion = loop.plan(pick, choice)                          # lines 7-9: Real2Sim, MPPI, arm
            if motion is None:
                continue
            loop.execute(pick, choice, motion)                        # line 10, then judge
        return loop.result(end_reason, time.perf_counter() - wall0)


@dataclass
class Choice:
    """What the robot chose on this pass: the detections left, the grasp and target, the place."""

    dets: list[Any]
    selection: Any
    place: int                 # index of the target's place in the loop's attempt record
    held: int                  # earlier picks at this place whose root held


@dataclass
class Motion:
    """What was planned for a pick: the MPPI plan, its uproot for the arm, the arm's segments."""

    plan: Any
    uproot: Any
    segments: list[Any]
    target_spec: Any


class RunRecorder:
    """Owns the run folder: every file a pick writes (scan, grasps, plan, outcome) goes through
    here, into ``out/pick_NN/``, and is listed in the pick's ``files``; ``out`` None writes nothing."""

    def __init__(self, out: Path | None) -> None:
        self.out = out

    def _folder(self, pick: Pick) -> Path:
        assert self.out is not None
        return self.out / f"pick_{pick.index + 1:02d}"

    def scan(self, pick: Pick, scan: Any, dets: list[Any]) -> None:
        if self.out is not None:
            pick.files.update(_write_scan(self._folder(pick), scan, dets))

    def grasps(self, pick: Pick, scan: Any, dets: list[Any], grasps: list[Any], selection: Any) -> None:
        if self.out is not None:
            pick.files.update(_write_grasps(self._folder(pick), scan, dets, grasps, selection))

    def plan(self, pick: Pick, plan: Any) -> None:
        if self.out is not None:
            from .report.plots import write_plan

            write_plan(plan, self._folder(pick), video=False)
            pick.files["plan"] = f"{self._folder(pick).name}/plan.png"

    def outcome(self, pick: Pick, log: Any, marks: list[tuple[str, float]], uproot: Any, f_safe_N: float) -> None:
        if self.out is not None and log.grip_trace:
            from .report.harvest import plot_pick

            folder = self._folder(pick)
            plot_pick(log.grip_trace, marks, uproot, pick.uproot_stretch, f_safe_N, pick.status,
                      folder / "outcome.png")
            pick.files["outcome"] = f"{folder.name}/outcome.png"


class HarvestLoop:
    """The harvesting loop's state and its steps (perceive, choose, plan, execute, judge): the
    real world, the camera, the grasp detector, the record of attempts by place, the picks."""

    def __init__(self, scene: Scene, cfg: Config, seed: int, recorder: RunRecorder, progress: Progress | None,
                 workers: int | None, video: bool) -> None:
        from .grasping import make_detector
        from .motion.rrt import seed_ompl
        from .robot.world import RealWorld, perturb_materials

        self.scene, self.cfg, self.seed, self.recorder, self.video = scene, cfg, seed, recorder, video
        self.note = progress or (lambda _msg: None)
        self.truth = perturb_materials(scene, cfg, seed)
        self.detector = make_detector(cfg.harvest.detector, cfg=cfg)
        seed_ompl(seed)
        self.picks: list[Pick] = []
        self.tried: list[tuple[np.ndarray, int]] = []   # (place, attempts)
        self.held_at: dict[int, int] = {}                # place index -> picks there whose root held
        self.frames: list[np.ndarray] = []
        self.workers = cfg.mppi.workers if workers is None else workers
        self.world = RealWorld(self.truth, cfg)
        self._last_frame = -1.0

    def __enter__(self) -> HarvestLoop:
        from .perception.camera import SimulatedDepthCamera
        from .sim.render import OrbitCamera

        self.camera = SimulatedDepthCamera(self.world.sim, self.cfg.perception,
                                           seed=np.random.SeedSequence([self.seed, 11]))
        self.view = OrbitCamera(*VIDEO_VIEW, width=480, height=360)
        self.frame()
        return self

    def __exit__(self, *exc: object) -> None:
        self.world.close()

    def frame(self) -> None:
        """A video frame of the real world, every ``VIDEO_PERIOD_S`` of its time."""
        if self.video and self.world.sim.time_s - self._last_frame >= VIDEO_PERIOD_S - 1e-9:
            self.frames.append(self.view.rgb(self.world.world))
            self._last_frame = self.world.sim.time_s

    # -- Algorithm 1 lines 2-4
    def perceive(self) -> tuple[Any, list[int], float]:
        """Scan, fuse and estimate; the detections not at a place that has used its attempts."""
        from .perception.perceive import perceive

        k, h = len(self.picks), self.cfg.harvest
        self.note(f"pick {k + 1}: scanning")
        t0 = time.perf_counter()
        scan = perceive(self.camera, self.scene.bed, self.cfg.perception, seed=self.seed * 1000 + k,
                        views=self.cfg.perception.scan.views)
        keep = [i for i, d in enumerate(scan.detections)
                if not any(_same_place(d.apex, place) and n >= h.max_attempts for place, n in self.tried)]
        return scan, keep, time.perf_counter() - t0

    def start_pick(self, scan: Any, keep: list[int], t_scan: float) -> Pick:
        pick = Pick(index=len(self.picks), detections=len(keep))
        self.picks.append(pick)
        pick.times_s["scan"] = t_scan
        self.recorder.scan(pick, scan, [scan.detections[i] for i in keep])
        return pick

    # -- lines 5-6
    def choose(self, pick: Pick, scan: Any, keep: list[int]) -> Choice | None:
        """Grasps on the fused bed, the target matched to them; the attempt counted at its place."""
        from .grasping import select_target

        dets = [scan.detections[i] for i in keep]
        t0 = time.perf_counter()
        grasps = self.detector.detect(scan.fusion, dets)
        selection = select_target(grasps, dets)
        pick.times_s["grasp"] = time.perf_counter() - t0
        if selection is None:
            pick.status, pick.reason = "no grasp", "no grasp candidate matched a detected mushroom"
            self.picks.pop()
            return None
        target = dets[selection.mushroom_index]
        pick.target_detection = keep[selection.mushroom_index]
        pick.grasp = selection.grasp.to_dict()
        pick.selection = selection.to_dict()
        place = next((i for i, (p, _) in enumerate(self.tried) if _same_place(p, target.apex)), None)
        if place is None:
            place = len(self.tried)
            self.tried.append((np.asarray(target.apex), 1))
        else:
            self.tried[place] = (self.tried[place][0], self.tried[place][1] + 1)
        pick.true_id = _truth_of(self.world, target.apex)
        self.recorder.grasps(pick, scan, dets, grasps, selection)
        return Choice(dets, selection, place, self.held_at.get(place, 0))

    # -- lines 7-9
    def plan(self, pick: Pick, choice: Choice) -> Motion | None:
        """Real2Sim, MPPI in the master, IK and RRT-Connect for the arm; None (and the pick's
        status) where a step fails."""
        from .motion.pick import UprootPlan, grasp_yaw, pick_segments
        from .planning.planner import plan_uprooting
        from .real2sim import hand_yaw, scene_from_detections
        from .sim.arm import ArmModel, UnreachableError

        cfg, h, k, world = self.cfg, self.cfg.harvest, pick.index, self.world
        index = choice.selection.mushroom_index
        # Real2Sim, with the yaw the arm can take nearest the grasp's (motion.pick.grasp_yaw)
        yaw = hand_yaw(choice.selection.grasp.orientation)
        master = scene_from_detections(choice.dets, self.scene.bed, index, yaw)
        spec = master.mushrooms[index]
        # one model of the perceived cell for the yaw and the motion (the target's yaw about its
        # own axis does not change its collision cylinder)
        with ArmModel(cfg, world.base, self.scene.bed, master.mushrooms) as model:
            try:
                yaw = grasp_yaw(model, grip_point(spec), yaw, world.arm.q(), grasp_opening_m(spec), spec.id,
                                h.approach_height_m)
            except UnreachableError as exc:
                pick.status, pick.reason = "unreachable", str(exc)
                return None
            master = fragile_neighbours(scene_from_detections(choice.dets, self.scene.bed, index, yaw), index, cfg)
            target_spec = master.mushrooms[index]
            self.note(f"pick {k + 1}: planning the uprooting of detection {pick.target_detection}")
            t0 = time.perf_counter()
            try:
                plan = plan_uprooting(master, index, planning_config(cfg, choice.held), seed=self.seed * 1000 + k,
                                      workers=self.workers)
            except ConfigError as exc:
                pick.times_s["plan"] = time.perf_counter() - t0
                pick.status, pick.reason = "plan failed", str(exc)
                return None
            pick.times_s["plan"] = time.perf_counter() - t0
            pick.plan = {k2: v for k2, v in plan.to_json().items() if k2 != "timing_s"}
            self.recorder.plan(pick, plan)
            if not plan.detached:
                pick.status, pick.reason = "plan failed", "the plan did not detach the mushroom in the master"
                return None
            self.note(f"pick {k + 1}: arm motion")
            t0 = time.perf_counter()
            uproot = UprootPlan(
                waypoints=plan.waypoints, grip_t_s=np.asarray(plan.log.t_s[:-1]),
                grip_N=grip_command_N(np.asarray(plan.log.actions)[:, 6], cfg),
                opening_m=grasp_opening_m(target_spec), initial_grip_N=plan.initial_grip_N,
                duration_s=float(plan.log.t_s[-1]))
            try:
                segments = pick_segments(model, world.arm.q(), uproot, target_spec, cfg,
                                         [s for s in master.mushrooms if s.id != index])
            except UnreachableError as exc:
                pick.times_s["motion"] = time.perf_counter() - t0
                pick.status, pick.reason = "unreachable", str(exc)
                return None
        pick.times_s["motion"] = time.perf_counter() - t0
        return Motion(plan, uproot, segments, target_spec)

    # -- line 10, and the judge
    def execute(self, pick: Pick, choice: Choice, motion: Motion) -> None:
        """Run the segments in the real world, then judge the pick from its ground truth."""
        from .robot.world import ExecutionLog

        world = self.world
        self.note(f"pick {pick.index + 1}: executing")
        t0 = time.perf_counter()
        log = ExecutionLog()
        attached_before = {m.spec.id: m.attached for m in world.sim.mushrooms}
        marks: list[tuple[str, float]] = []
        for seg in motion.segments:
            marks.append((seg.name, world.sim.time_s))
            if seg.open_to_m is not None:
                world.gripper.open(seg.open_to_m)
            world.run(seg.t, seg.q, seg.qd, seg.grip_N, log, self.frame, watch=pick.true_id)
            if seg.hold_s > 0:
                world.settle(seg.hold_s, log, self.frame)
        pick.times_s["execute_wall"] = time.perf_counter() - t0
        pick.segments_s = {seg.name: round(seg.duration_s, 3) for seg in motion.segments}
        pick.uproot_stretch = next((seg.notes.get("time_stretch", 1.0) for seg in motion.segments
                                    if seg.name == "uproot"), 1.0)
        self.judge(pick, choice, log, marks, attached_before)
        self.recorder.outcome(pick, log, marks, motion.uproot, self.cfg.gripper.f_safe_N)
        self.note(f"pick {pick.index + 1}: {pick.status}")

    def judge(self, pick: Pick, choice: Choice, log: Any, marks: list[tuple[str, float]],
              attached_before: dict[int, bool]) -> None:
        """The pick's outcome from the real world's ground truth (judging only, never planning)."""
        world = self.world
        if pick.true_id is not None:
            fail = world.sim.failures[world.sim.mushrooms.index(world.sim.mushroom(pick.true_id))]
            if fail is not None and attached_before.get(pick.true_id, False):   # not a loose one's old failure
                pick.real_detach_s = round(fail.time_s - dict(marks)["uproot"], 4)
        pick.robot_s = log.sim_s
        _judge(world, pick, log, attached_before, self.cfg)
        if pick.status == "not detached":   # seen by a real robot too: the cap did not come up
            self.held_at[choice.place] = choice.held + 1
        for i in pick.collateral_detached:
            when = log.detach_time_s.get(i, 0.0)
            pick.collateral_during[i] = next((name for name, t in reversed(marks) if t <= when), "?")

    def result(self, end_reason: str, wall_s: float) -> HarvestResult:
        """The run's verdict, per true mushroom."""
        f_safe = self.cfg.gripper.f_safe_N
        peak: dict[int, float] = {}
        for p in self.picks:
            for mid, f in p.grip_peaks_N.items():
                peak[mid] = max(peak.get(mid, 0.0), f)
        torn = set().union(*(p.collateral_detached for p in self.picks))
        mushrooms = []
        for spec in self.truth.mushrooms:
            f = peak.get(spec.id, 0.0)
            mushrooms.append({"id": spec.id, "harvested": self.world.in_bin(spec.id),
                              "peak_grip_force_N": round(f, 4), "bruised": bool(f > f_safe),
                              "attempts": sum(1 for p in self.picks if p.true_id == spec.id),
                              "collateral": spec.id in torn})
        ok = sum(1 for m in mushrooms if m["harvested"] and not m["bruised"])
        return HarvestResult(self.scene, self.truth, self.picks, mushrooms, len(torn),
                             ok / len(mushrooms) if mushrooms else 0.0, wall_s, end_reason, self.frames)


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
