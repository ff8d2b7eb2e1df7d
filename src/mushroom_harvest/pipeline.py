"""Algorithm 1 of the paper: the harvesting loop, stage by stage.

    while mushrooms are detected:                                   harvest()
        depth images, point cloud, TSDF, poses <- scan              HarvestLoop.perceive     (l. 2-4)
        grasp candidates <- grasp detector on the TSDF              HarvestLoop.choose       (l. 5)
        target <- best grasp matched to the nearest mushroom          (grasping.select_target) (l. 6)
        master sim <- scene from the estimates (Real2Sim)           HarvestLoop.plan         (l. 7)
        waypoints <- MPPI uprooting plan in the master                (planning.plan_uprooting) (l. 8)
        trajectory <- IK + RRT-Connect                                (motion.pick_segments)  (l. 9)
        execute in the "real world", sensing the outcome            HarvestLoop.execute      (l. 10)
        judge the pick (ground truth, never used to plan)           HarvestLoop.judge

``RunRecorder`` owns the run folder's files (each pick's scan, grasps, plan, outcome and the
executed motion; after every pick the summary, the report and the record ``resume.json`` that
``harvest --resume`` continues an interrupted run from).

The robot knows only what it senses. Its picture of the bed is the scan: the detections, and the
casing at the height of the plane fitted to the fused cloud (the bed file's tray only aims the
camera and bounds the fused region). Its picture of a pick's outcome is its own sensors (``Sensed``):
after the lift, and again just before the drop, the hand holds a cap when its fingers stopped
apart (``HELD_WIDTH_M``) with both fingertip sensors loaded (``TOUCH_N``). Its verdict:

- held before the drop: **freed and held** (and dropped into the bin);
- held after the lift but not before the drop: **freed and dropped** on the way;
- not held after the lift: the next pass's scan decides: a mushroom still standing at the place
  (apex within ``STANDING_DROP_M`` of the detected height) is **rooted**, otherwise it was freed
  and dropped (and may lie loose in the bed, where a later scan can find it).

Its bookkeeping of attempts is by place: a detection within ``SAME_PLACE_M`` (in x, y) of an
earlier target is the same mushroom. Rule for failures: a mushroom that is still standing after a
pick is tried again on a later pass, up to ``harvest.max_attempts`` picks in all, planned against an
S_y ``harvest.retry_yield_gain`` higher for each pick there that the robot judged *rooted*; a place
whose pick could not be planned or executed (no IK, no collision-free path, the plan did not detach
it) counts as an attempt too; a place that has used its attempts is skipped. The loop ends when no
detection is left that is not skipped, or after ``harvest.max_picks`` picks.

Selective harvesting: only detections perception marks ``ready`` (cap diameter at least
``harvest.min_cap_diameter_m``) are targets; pins and small buttons are left to grow, and stay in
every master as neighbours to protect (with the most fragile roots, ``fragile_neighbours``). When no
ready detection is left the loop ends, as on an empty bed. The judge scores the small ones (true cap
below the threshold) at the end: left standing, disturbed or torn out (``selective_counts``).

Ground truth (which true mushroom a pick was aimed at, whether it reached the bin, the squeeze on
each cap at every physics step, collateral) is read from the real world only inside its
``judging()`` block, by the judge, to *score* the run; the real world refuses it anywhere else.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, ConfigError
from .files import write_atomic
from .panda import PARK_Q
from .scene import Scene, scene_from_dict
from .task import grasp_opening_m, grip_command_N, grip_height

SAME_PLACE_M = 0.015
TRUTH_MATCH_M = 0.03
HELD_WIDTH_M = 0.005     # fingers closed on nothing come together; any cap (>= 20 mm) keeps them this far apart
TOUCH_N = 0.1            # a fingertip sensor reading above this touches something
STANDING_DROP_M = 0.01   # a mushroom seen at its place no more than this below its detected apex still stands
VERDICTS = ("rooted", "freed and held", "freed and dropped")
#: What the judge's outcome means in the robot's terms (to score the robot's own verdicts).
VERDICT_OF_STATUS = {"harvested": "freed and held", "lost": "freed and dropped", "not detached": "rooted"}
RESUME_FILE = "resume.json"
EXECUTORS = ("sim", "export")
#: Published whole cycles per mushroom (arm motion and everything else), to put ours beside.
REFERENCE_CYCLE_S = (("Reed et al., Silsoe harvester (2001)", 6.5), ("commercial picker (about)", 1.8))
ARM_RADIUS_M = 0.08      # the arm's links and hand as balls this big, for what they hide from the camera
VIDEO_PERIOD_S = 0.1
RERUN_PERIOD_S = 0.02    # the real world's bodies on a Rerun recording this often (simulated s)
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
    hold: dict[str, float] | None = None  # the arm's grasp: yaw, grip height and how far a rough casing raised it
    plan: dict[str, Any] | None = None
    status: str = "planned"              # harvested | not detached | lost | unreachable | plan failed
    reason: str = ""
    detached: bool = False
    harvested: bool = False
    place: int | None = None             # index of the target's place in the record of attempts
    verdict: str = ""                    # the robot's own: rooted | freed and held | freed and dropped
    sensed: dict[str, Any] = field(default_factory=dict)   # its readings after the lift and before the drop
    closed_loop: dict[str, Any] | None = None               # the closed-loop uproot's record
    peak_grip_force_N: float = 0.0       # on the target's cap, the whole pick, peak over physics steps
    collateral_detached: list[int] = field(default_factory=list)
    collateral_during: dict[int, str] = field(default_factory=dict)   # the segment each was torn out in
    disturbed: list[int] = field(default_factory=list)
    grip_peaks_N: dict[int, float] = field(default_factory=dict)   # fingers on each true cap, peak per physics step
    grip_over_f_safe_s: dict[int, float] = field(default_factory=dict)   # and the time each spent above f_safe
    grip_peak_during: dict[int, str] = field(default_factory=dict)       # the segment each peak fell in
    max_tracking_error_rad: float = 0.0
    segments_s: dict[str, float] = field(default_factory=dict)   # duration of each executed segment
    uproot_stretch: float = 1.0          # time stretch the arm's limits forced on the plan's uproot
    centred_mm: float | None = None      # how far the compliant close moved the hand across its fingers (mm)
    real_detach_s: float | None = None   # when the target's root failed, s after the uproot began
    times_s: dict[str, float] = field(default_factory=dict)
    robot_s: float = 0.0                 # simulated time the arm moved (s)
    files: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Pick:
        """A pick from ``to_json`` after a JSON round trip (which turns int keys into strings)."""
        d = dict(data)
        for key in ("grip_peaks_N", "grip_over_f_safe_s", "collateral_during", "grip_peak_during"):
            d[key] = {int(k): v for k, v in d.get(key, {}).items()}
        return cls(**d)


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
    executor: str = "sim"

    def summary(self) -> dict[str, Any]:
        n = len(self.mushrooms)
        harvested = sum(m["harvested"] for m in self.mushrooms)
        bruised = sum(m["bruised"] for m in self.mushrooms)
        split: dict[str, float] = {}
        for p in self.picks:
            for k, v in p.times_s.items():
                split[k] = split.get(k, 0.0) + v
        # per mushroom harvested (an export run: per mushroom planned and written)
        done = harvested or sum(p.status == "exported" for p in self.picks)
        per = {k: round(v / max(done, 1), 3) for k, v in split.items()}
        robot = sum(p.robot_s for p in self.picks)
        compute = sum(v for k, v in split.items() if k != "execute_wall")
        arm: dict[str, float] = {}
        for p in self.picks:
            for k, v in p.segments_s.items():
                arm[k] = arm.get(k, 0.0) + v
        judged = [p for p in self.picks if p.verdict and p.status in VERDICT_OF_STATUS]
        ready = [m for m in self.mushrooms if not m.get("small", False)]
        ready_harvested = sum(m["harvested"] for m in ready)
        return {
            "mushrooms": self.mushrooms,
            "collateral_detached": self.collateral_detached,
            "success_rate": self.success_rate,
            "harvest_rate": harvested / n if n else 0.0,
            "bruise_rate": bruised / n if n else 0.0,
            "picks": len(self.picks),
            "harvested": harvested,
            # selective harvesting: the ready ones (true cap >= harvest.min_cap_diameter_m) and the small
            "ready_total": len(ready),
            "ready_harvested": ready_harvested,
            "ready_harvest_rate": ready_harvested / len(ready) if ready else 0.0,
            **selective_counts(self.mushrooms),
            "wall_s": self.wall_s,
            "end_reason": self.end_reason,
            "executor": self.executor,
            "time_per_mushroom_s": {
                "computation": round(compute / max(harvested, 1), 3),
                "robot_motion": round(robot / max(harvested, 1), 3),
                "total": round((compute + robot) / max(harvested, 1), 3),
                "split": per,
            },
            "cycle_per_mushroom_s": {   # where the time of one mushroom goes (computing: wall s here)
                "scan": per.get("scan", 0.0), "perception": per.get("perception", 0.0),
                "grasp": per.get("grasp", 0.0),
                "plan": round(sum(per.get(k, 0.0) for k in ("plan", "motion", "park", "closed_loop")), 3),
                "arm_motion": round(robot / max(done, 1), 3),
                "arm_motion_split": {k: round(v / max(done, 1), 3) for k, v in arm.items()},
                "reference_whole_cycle_s": dict(REFERENCE_CYCLE_S)},
            "sensing": {   # the robot's own verdicts against the judge's
                "verdicts": {v: sum(p.verdict == v for p in self.picks) for v in VERDICTS},
                "judged": len(judged),
                "agree": sum(VERDICT_OF_STATUS[p.status] == p.verdict for p in judged)},
            "pick_log": [p.to_json() for p in self.picks],
        }


def selective_counts(mushrooms: list[dict[str, Any]]) -> dict[str, int]:
    """The judge's counts of the small mushrooms (entries of ``HarvestLoop.result``'s ``mushrooms``
    with ``small`` true) at the end of a run: ``left_standing`` (root holds, not disturbed),
    ``small_disturbed`` (root holds, moved more than ``harvest.disturbed_mm``) and ``small_torn_out``
    (root failed: torn out picking another, detached or harvested by mistake). A grower's loss is
    the last; the second may bruise or loosen a button."""
    small = [m for m in mushrooms if m.get("small", False)]
    standing = [m for m in small if m["attached"] and not m["harvested"] and not m["collateral"]]
    disturbed = sum(bool(m["disturbed"]) for m in standing)
    return {"small_total": len(small), "left_standing": len(standing) - disturbed, "small_disturbed": disturbed,
            "small_torn_out": len(small) - len(standing)}


Progress = Callable[[str], None]


def left_to_grow(detections: list[Any]) -> str:
    """What the end reason adds where the scan saw small mushrooms (not ``ready``): how many were left."""
    small = sum(not d.ready for d in detections)
    return f": {small} small one{'s' if small != 1 else ''} left to grow" if small else ""


def select_ready(grasps: list[Any], dets: list[Any]) -> Any:
    """``grasping.select_target`` restricted to the ``ready`` detections: the best-ranked grasp whose
    nearest cap (among all ``dets``, pins included) is a ready one; None when none is."""
    from .grasping import select_target

    options = [select_target(grasps, dets, mushroom_index=i) for i, d in enumerate(dets) if d.ready]
    return min((s for s in options if s is not None), key=lambda s: s.scores["rank"], default=None)


def _same_place(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.linalg.norm(np.asarray(a)[:2] - np.asarray(b)[:2]) < SAME_PLACE_M)


def harvest(scene: Scene, cfg: Config, seed: int = 0, out: Path | None = None, video: bool = False,
            progress: Progress | None = None, workers: int | None = None, resume: bool = False,
            rerun: Path | None = None, executor: str = "sim") -> HarvestResult:
    """Run Algorithm 1 on ``scene`` (its materials perturbed to the true ones) until done.

    With ``out``, the summary, the report and the resume record are written after every pick, so an
    interrupted run (KeyboardInterrupt, which the command line also raises on SIGTERM) leaves all
    that its finished picks did; ``resume`` continues the run recorded in ``out`` (``resume_harvest``).
    ``rerun``: a Rerun recording (.rrd) of the run (``RunRecorder``). ``executor``: ``sim`` runs the
    picks in the simulated cell; ``export`` plans every detected mushroom of one scan in turn and
    writes each pick's ``trajectory.json`` without running it (``robot/executor.py``)."""
    wall0 = time.perf_counter()
    end_reason = "attempt limit reached"
    with HarvestLoop(scene, cfg, seed, RunRecorder(out, rerun), progress, workers, video, executor) as loop:
        if resume and loop.export:
            raise ConfigError("an export run has nothing to resume: run it again")
        if resume:
            wall0 -= loop.replay()
        try:
            while len(loop.picks) < cfg.harvest.max_picks:
                scan, keep, t_scan = loop.perceive()                      # lines 2-4: scan, fuse, estimate
                ready = [i for i in keep if scan.detections[i].ready]
                if not ready:
                    end_reason = loop.export_end() if loop.export else \
                        "no mushroom left to pick" if not scan.detections else \
                        "only skipped mushrooms left" if not keep or any(d.ready for d in scan.detections) \
                        else "no ready mushroom left"
                    end_reason += left_to_grow(scan.detections)
                    loop.note(f"the loop ends: {end_reason}")
                    break
                pick = loop.start_pick(scan, keep, t_scan)
                choice = loop.choose(pick, scan, keep)                    # lines 5-6: grasps, target
                if choice is None:
                    end_reason = "no grasp found for the remaining mushrooms"
                    break
                motion = loop.plan(pick, choice)                          # lines 7-9: Real2Sim, MPPI, arm
                if motion is not None:
                    loop.execute(pick, choice, motion)                    # line 10, then judge
                elif loop.export:   # the same scan would plan it the same way: not retried
                    loop.tried[choice.place] = (loop.tried[choice.place][0], cfg.harvest.max_attempts)
                loop.checkpoint(time.perf_counter() - wall0)
        except KeyboardInterrupt:
            loop.interrupted(time.perf_counter() - wall0)
            raise
        result = loop.result(end_reason, time.perf_counter() - wall0)
        # a park before the last scan belongs to no pick: the resume record stays the last pick's
        loop.recorder.checkpoint(loop, result.summary(), resume_record=not loop.moved)
        return result


def resume_harvest(out: Path, progress: Progress | None = None, workers: int | None = None,
                   rerun: Path | None = None) -> HarvestResult:
    """Continue the run recorded in ``out`` (``resume.json``): the same bed, configuration and seed;
    the finished picks' executed motions replayed into a fresh real world (checked against the
    record), the loop's record of attempts restored, then the loop goes on from the next pass."""
    record = read_resume(out)
    if record.get("executor", "sim") != "sim":
        raise ConfigError(f"{out}: an export run (--executor export) ran nothing to resume from: run it again")
    scene = scene_from_dict(record["scene"], where=f"{out}/{RESUME_FILE}: scene")
    cfg = Config.from_dict(record["config"], where=f"{out}/{RESUME_FILE}: config")
    return harvest(scene, cfg, seed=int(record["seed"]), out=out, video=bool(record["video"]), progress=progress,
                   workers=workers, resume=True, rerun=rerun)


LOOP_STATE_FILE = "loop_state.json"   # pick_NN/: the loop's record of attempts as that pick left it
LOOP_STATE_KEYS = ("tried", "held_at", "pending", "apexes_after", "sim_time_s", "wall_s")


def redo_pick(run: Path, index: int, out: Path, settings: Sequence[str] = (), progress: Progress | None = None,
              workers: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run pick ``index`` (0-based) of the harvest run recorded in ``run`` again, into ``out``: a
    fresh real world into which the picks before it are replayed as they ran (their executed
    motions, checked against where they left the bed), the loop's record of attempts as they left
    it (``pick_NN/loop_state.json``), then that one pick with the run's bed, seed and configuration
    and ``settings`` (``--set`` overrides), as the loop would have made it. With no settings it is
    the recorded pick again; with some, what they change in it (a debugging tool: how a change
    would have done on the pick a run lost). Returns the recorded pick and the redone one, as
    their pick-log entries (the redone one None where the loop ended before it)."""
    import shutil

    from .config import with_active_settings, with_settings

    record = read_resume(run)
    picks = record["picks"]
    if not 0 <= index < len(picks):
        raise ConfigError(f"{run}: pick {index + 1} is not in the record (it has picks 1-{len(picks)})")
    if Path(out).resolve() == Path(run).resolve():
        raise ConfigError(f"--out {out}: must not be the recorded run's folder")
    scene = scene_from_dict(record["scene"], where=f"{run}/{RESUME_FILE}: scene")
    cfg = Config.from_dict(record["config"], where=f"{run}/{RESUME_FILE}: config")
    cfg = with_active_settings(with_settings(cfg.replace(harvest={"max_picks": index + 1}), settings))
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (out / RESUME_FILE).is_file():   # only an earlier run's folder is cleared
            raise ConfigError(f"--out {out}: not empty and not a harvest run's folder: give a new one")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    if index == 0:
        harvest(scene, cfg, seed=int(record["seed"]), out=out, progress=progress, workers=workers)
    else:
        state_path = run / f"pick_{index:02d}" / LOOP_STATE_FILE
        if not state_path.is_file():
            raise ConfigError(f"{state_path}: missing (a run recorded before the loop's state was kept per pick "
                              "cannot be redone from its middle)")
        state = json.loads(state_path.read_text())
        before = [dict(p, verdict=v) for p, v in zip(picks[:index], state.pop("verdicts"), strict=False)]
        for p in before:
            for name in p["files"].values():
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(run / name, out / name)
        redo = dict(record, **state, picks=before, config=cfg.to_dict(), video=False)
        write_atomic(out / RESUME_FILE, json.dumps(redo, indent=2, default=float))
        harvest(scene, cfg, seed=int(record["seed"]), out=out, progress=progress, workers=workers, resume=True)
    done = json.loads((out / "summary.json").read_text())["pick_log"]
    return picks[index], (done[index] if len(done) > index else None)


def read_resume(out: Path) -> dict[str, Any]:
    path = Path(out) / RESUME_FILE
    if not path.is_file():
        raise ConfigError(f"{path}: no run record to resume (a harvest run folder has one after its first pick)")
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not a run record ({exc})") from None
    if not isinstance(record, dict) or record.get("format") != 1:
        raise ConfigError(f"{path}: not a run record of this version (format {record.get('format')!r})")
    return record


@dataclass
class Choice:
    """What the robot chose on this pass: the detections left, the grasp and target, the place."""

    dets: list[Any]
    selection: Any
    place: int                 # index of the target's place in the loop's attempt record
    held: int                  # earlier picks at this place whose root held
    cloud: Any = None          # the fused scan's points (what the grasp keeps the fingers off)


@dataclass
class Motion:
    """What was planned for a pick: the MPPI plan, its uproot for the arm, the arm's segments."""

    plan: Any
    uproot: Any
    segments: list[Any]
    target_spec: Any
    master: Any = None         # the Real2Sim scene the plan was made in
    plan_cfg: Any = None       # and the master's configuration (closed loop re-plans with both)


class RunRecorder:
    """Owns the run folder: every file a pick writes (scan, grasps, plan, outcome, the executed
    motion) goes through here, into ``out/pick_NN/``, and is listed in the pick's ``files``; after
    every pick, ``summary.json``, ``report.html`` and ``resume.json``; ``out`` None writes nothing."""

    def __init__(self, out: Path | None, rerun: Path | None = None) -> None:
        self.out = out
        self.summary: dict[str, Any] | None = None   # the last one written
        self.rerun_path = rerun
        self.rec: Any = None          # the open Rerun recording (report.recording.Recording), if any
        self._last_bodies = -1.0

    def open(self, label: str) -> None:
        if self.rerun_path is not None:
            from .report.recording import Recording

            self.rec = Recording(self.rerun_path, name=label)

    def close(self) -> None:
        if self.rec is not None:
            self.rec.close()
            self.rec = None

    def world(self, world: Any) -> None:
        """The real world's bodies and the robot's sensing on the recording, every ``RERUN_PERIOD_S``
        of simulated time (an observer's view, as the video's: the judge's truth opened for it)."""
        if self.rec is None or world.sim.time_s - self._last_bodies < RERUN_PERIOD_S - 1e-9:
            return
        t = self._last_bodies = world.sim.time_s
        links = world.world.p.getLinkStates(world.arm.body.uid, list(range(world.arm.body.num_joints)))
        arm = np.array([world.arm.base.position] + [ls[4] for ls in links])
        with world.judging():
            caps = world.apexes()
        self.rec.log_bodies(t, {"hand": world.gripper.pose()}, path="world/real")
        self.rec.log_bodies(t, {f"mushroom_{i}": a for i, a in caps.items()}, path="world/real/mushrooms")
        self.rec.log_strip("world/real/arm", t, arm)
        sensed = world.sense()
        for i, f in enumerate(sensed.finger_force_N):
            self.rec.log_scalar(f"plots/real/finger_{i}_N", t, float(f))
        self.rec.log_scalar("plots/real/width_mm", t, sensed.width_m * 1e3)

    def checkpoint(self, loop: HarvestLoop, summary: dict[str, Any], video: str | None = None,
                   resume_record: bool = True) -> None:
        """The run's summary, report and (``resume_record``) resume record as of the last finished
        pick (atomically)."""
        from .report.harvest import report_html

        summary.update({"seed": loop.seed, "engine": loop.cfg.mppi.engine})
        self.summary = summary
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        write_atomic(self.out / "summary.json", json.dumps(summary, indent=2, default=float))
        write_atomic(self.out / "report.html", report_html(summary, video))
        if resume_record:
            record = loop.record()
            write_atomic(self.out / RESUME_FILE, json.dumps(record, indent=2, default=float))
            if loop.picks[:loop.finished]:   # the loop as this pick left it, for ``redo_pick``
                state = {k: record[k] for k in LOOP_STATE_KEYS}
                state["verdicts"] = [p["verdict"] for p in record["picks"]]
                folder = self._folder(loop.picks[loop.finished - 1])
                folder.mkdir(parents=True, exist_ok=True)
                write_atomic(folder / LOOP_STATE_FILE, json.dumps(state, default=float))

    def executed(self, pick: Pick, segments: list[Any]) -> None:
        """The segments as the real world ran them (``pick_NN/executed.npz``), for a resume to replay."""
        if self.out is None:
            return
        folder = self._folder(pick)
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {}
        meta = []
        for i, seg in enumerate(segments):
            arrays[f"t_{i}"], arrays[f"q_{i}"], arrays[f"qd_{i}"], arrays[f"qdd_{i}"] = seg.t, seg.q, seg.qd, seg.qdd
            if seg.grip_N is not None:
                arrays[f"grip_{i}"] = np.asarray(seg.grip_N)
            meta.append({"name": seg.name, "open_to_m": seg.open_to_m, "hold_s": seg.hold_s})
        arrays["meta"] = np.array(json.dumps(meta))
        tmp = folder / ".executed.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, folder / "executed.npz")
        pick.files["executed"] = f"{folder.name}/executed.npz"

    def forget(self, pick: Pick) -> None:
        """A pick starts: files an earlier run left under its folder name go (a stale trajectory.json
        must not pass for this run's)."""
        if self.out is not None:
            for name in ("trajectory.json", "executed.npz"):
                (self._folder(pick) / name).unlink(missing_ok=True)

    def trajectory(self, pick: Pick, segments: list[Any], waypoints: list[Any], cfg: Config,
                   target: dict[str, Any] | None = None) -> None:
        """The pick's segments as a robot stack runs them (``pick_NN/trajectory.json``, format in
        ``motion/export.py``)."""
        if self.out is None:
            return
        from .motion.export import trajectory_document

        folder = self._folder(pick)
        folder.mkdir(parents=True, exist_ok=True)
        doc = trajectory_document(segments, waypoints, cfg.gripper.max_opening_m, cfg.gripper.f_safe_N, target,
                                  cfg.harvest.grasp_speed_m_s)
        write_atomic(folder / "trajectory.json", json.dumps(doc, separators=(",", ":")))
        pick.files["trajectory"] = f"{folder.name}/trajectory.json"

    def load_executed(self, pick: Pick) -> list[Any]:
        from .motion.trajectory import Segment

        assert self.out is not None
        path = self.out / pick.files["executed"]
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            return [Segment(m["name"], data[f"t_{i}"], data[f"q_{i}"], data[f"qd_{i}"],
                            grip_N=data.get(f"grip_{i}", None), open_to_m=m["open_to_m"], hold_s=m["hold_s"],
                            qdd=data.get(f"qdd_{i}", None)) for i, m in enumerate(meta)]

    def _folder(self, pick: Pick) -> Path:
        assert self.out is not None
        return self.out / f"pick_{pick.index + 1:02d}"

    def scan(self, pick: Pick, scan: Any, dets: list[Any], t_s: float) -> None:
        if self.out is not None:
            pick.files.update(_write_scan(self._folder(pick), scan, dets))
        if self.rec is not None:
            self.rec.log_perception(scan, t_s=t_s)
            self.rec.log_event(t_s, f"pick {pick.index + 1}: scan, {len(scan.detections)} detections")

    def grasps(self, pick: Pick, scan: Any, dets: list[Any], grasps: list[Any], selection: Any, t_s: float) -> None:
        if self.out is not None:
            pick.files.update(_write_grasps(self._folder(pick), scan, dets, grasps, selection))
        if self.rec is not None:
            self.rec.log_grasps(grasps, selection, dets, t_s=t_s)

    def executed_plan(self, pick: Pick, plan: Any, uproot_start_s: float) -> None:
        """The master's plan on the recording, from when the real uproot began."""
        if self.rec is not None:
            self.rec.log_plan(plan, t0_s=uproot_start_s, path=f"world/plan/pick_{pick.index + 1:02d}")
            self.rec.log_event(uproot_start_s, f"pick {pick.index + 1}: uproot ({pick.status})")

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

    def contacts(self, pick: Pick, trace: Any, marks: list[tuple[str, float]]) -> None:
        """The judge's contact trace of the pick's target: ``contacts.npz`` and ``contacts.png``."""
        folder = self._folder(pick)
        folder.mkdir(parents=True, exist_ok=True)
        trace.save(folder / "contacts.npz", list(marks))
        trace.plot(folder / "contacts.png", list(marks), pick.status)
        pick.files["contacts"] = f"{folder.name}/contacts.npz"
        pick.files["contacts_plot"] = f"{folder.name}/contacts.png"


class HarvestLoop:
    """The harvesting loop's state and its steps (perceive, choose, plan, execute, judge): the
    real world, the camera, the grasp detector, the record of attempts by place, the picks."""

    def __init__(self, scene: Scene, cfg: Config, seed: int, recorder: RunRecorder, progress: Progress | None,
                 workers: int | None, video: bool, executor: str = "sim") -> None:
        from .grasping import make_detector
        from .motion.rrt import seed_ompl
        from .robot.executor import PlanOnly
        from .robot.world import RealWorld, perturb_materials

        self.scene, self.cfg, self.seed, self.recorder, self.video = scene, cfg, seed, recorder, video
        self.cell = scene.bed          # the configured tray: it aims the camera and bounds the fused region
        self.perceived = scene.bed     # the bed as the last scan saw it (``start_pick``)
        self.note = progress or (lambda _msg: None)
        self.truth = perturb_materials(scene, cfg, seed)
        self.detector = make_detector(cfg.harvest.detector, cfg=cfg)
        seed_ompl(seed)
        self.picks: list[Pick] = []
        self.finished = 0                                # picks whose records are complete
        self.tried: list[tuple[np.ndarray, int]] = []   # (place, attempts)
        self.held_at: dict[int, int] = {}                # place index -> picks there the robot judged rooted
        self.pending: list[tuple[int, np.ndarray]] = []  # (pick index, detected apex): verdict left to the rescan
        self.frames: list[np.ndarray] = []
        self.workers = cfg.mppi.workers if workers is None else workers
        if executor not in EXECUTORS:
            raise ConfigError(f"executor {executor!r}: one of {', '.join(EXECUTORS)}")
        if executor == "export" and cfg.harvest.uproot_control == "closed-loop":
            raise ConfigError("harvest.uproot_control = closed-loop re-plans from the robot's sensing while it moves: "
                              "it cannot be exported (use open-loop with --executor export)")
        self.world = RealWorld(self.truth, cfg)
        self.export = executor == "export"
        # the robot the picks run on: the simulated cell, or nothing (the files are the product)
        self.robot: Any = PlanOnly(self.world.sense().q_rad, cfg.gripper.max_opening_m) if self.export \
            else self.world
        self.first_scan: Any = None       # export: the bed does not change, one scan serves every pick
        self.scan_reused = False
        self.moved_wall_s = 0.0           # wall time of the check (and plan) of a park before the scan
        self.obstacles: tuple = ()        # the last master's mushrooms (the park's collision model)
        self.moved: list[Any] = []        # segments run before the current pick's scan (a park)
        self.ran: list[Any] = []          # the current pick's segments as run, the park included
        self.current: Pick | None = None
        self.waypoints: list[Any] = []
        self.target_info: dict[str, Any] | None = None
        self._last_frame = -1.0

    def __enter__(self) -> HarvestLoop:
        from .perception.camera import SimulatedDepthCamera
        from .sim.render import OrbitCamera

        self.camera = SimulatedDepthCamera(self.world.world, self.cfg.perception,
                                           seed=np.random.SeedSequence([self.seed, 11]))
        self.view = OrbitCamera(*VIDEO_VIEW, width=480, height=360)
        self.recorder.open(f"harvest, seed {self.seed}")
        self.frame()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.recorder.close()
        finally:
            self.world.close()

    def frame(self) -> None:
        """A video frame of the real world, every ``VIDEO_PERIOD_S`` of its time (and its bodies on
        the Rerun recording)."""
        self.recorder.world(self.world)
        if self.video and self.world.sim.time_s - self._last_frame >= VIDEO_PERIOD_S - 1e-9:
            self.frames.append(self.view.rgb(self.world.world))
            self._last_frame = self.world.sim.time_s

    # -- Algorithm 1 lines 2-4
    def perceive(self) -> tuple[Any, list[int], float]:
        """Scan, fuse and estimate; settle the verdicts left to this scan; the detections not at a
        place that has used its attempts."""
        from .perception.perceive import perceive

        k, h = len(self.picks), self.cfg.harvest
        t0 = time.perf_counter()
        if self.first_scan is not None:
            scan = self.first_scan
            t0 = time.perf_counter()       # a scan reused costs nothing
            self.scan_reused = True
        else:
            self.clear_view()
            self.note(f"pick {k + 1}: scanning")
            t0 = time.perf_counter()
            self.camera.reseed(np.random.SeedSequence([self.seed, 11, k]))
            scan = perceive(self.camera, self.cell, self.cfg.perception, seed=self.seed * 1000 + k,
                            views=self.cfg.perception.scan.views, ready_diameter_m=h.min_cap_diameter_m)
            if self.export:
                self.first_scan = scan
        self.settle_verdicts(scan.detections)
        keep = [i for i, d in enumerate(scan.detections)
                if not any(_same_place(d.apex, place) and n >= h.max_attempts for place, n in self.tried)]
        return scan, keep, time.perf_counter() - t0

    def export_end(self) -> str:
        """Why an export run ended: what of the scan's mushrooms it planned."""
        done = sum(p.status == "exported" for p in self.picks)
        if self.first_scan is None or not self.first_scan.detections:
            return "no mushroom detected"
        failed = len(self.picks) - done
        return (f"every detected mushroom planned: {done} exported" + (f", {failed} could not be planned"
                                                                        if failed else ""))

    def clear_view(self) -> None:
        """Park the arm first where, by its own model, it would hide part of the bed from a scan view
        (the drop-off pose does not, with the default cell: the arm scans from where it dropped),
        or before every scan with ``harvest.scan_from = park``."""
        from .motion.pick import park_segment
        from .perception.scan import arc_poses, hides_bed
        from .robot.executor import ExecutionLog
        from .sim.arm import ArmModel, UnreachableError

        t0 = time.perf_counter()
        bed = self.perceived
        q = self.robot.commanded_q
        poses = arc_poses(self.cfg.perception.scan, self.cell, self.cfg.perception.scan.views)
        with ArmModel(self.cfg, self.world.base, bed, self.obstacles) as model:
            in_view = hides_bed(model.body_points(q), ARM_RADIUS_M, poses, self.cell)
            if not in_view and not (self.cfg.harvest.scan_from == "park" and np.abs(q - PARK_Q).max() > 1e-3):
                self.moved_wall_s += time.perf_counter() - t0
                return
            try:
                seg = park_segment(model, q, self.cfg)
            except UnreachableError as exc:
                self.note(f"the arm hides the bed but cannot park ({exc}): scanning from here")
                return
            finally:
                self.moved_wall_s += time.perf_counter() - t0
        self.note("parking out of the camera's view")
        log = ExecutionLog()
        self.robot.execute([seg], log, self.frame)
        self.moved.append(seg)

    def settle_verdicts(self, detections: list[Any]) -> None:
        """A pick that came up without its cap: rooted if the scan still sees a mushroom standing at
        the place, freed and dropped if not."""
        for index, apex in self.pending:
            pick = self.picks[index]
            standing = any(_same_place(d.apex, apex) and d.apex[2] > apex[2] - STANDING_DROP_M for d in detections)
            pick.verdict = "rooted" if standing else "freed and dropped"
            if standing and pick.place is not None:
                self.held_at[pick.place] = self.held_at.get(pick.place, 0) + 1
        self.pending = []

    def start_pick(self, scan: Any, keep: list[int], t_scan: float) -> Pick:
        pick = Pick(index=len(self.picks), detections=len(keep))
        self.picks.append(pick)
        self.current, self.ran, self.moved = pick, list(self.moved), []
        self.waypoints, self.target_info = [], None     # the uproot's, once it is executed
        self.recorder.forget(pick)
        for seg in self.ran:
            pick.robot_s += seg.duration_s
            pick.segments_s[seg.name] = round(pick.segments_s.get(seg.name, 0.0) + seg.duration_s, 3)
        if self.moved_wall_s:   # checking whether to park before the scan, and planning the park
            pick.times_s["park"] = self.moved_wall_s
        self.moved_wall_s = 0.0
        capture = 0.0 if self.scan_reused else float(scan.times_s.get("render", 0.0))
        pick.times_s["scan"] = capture                      # the simulated camera's frames
        pick.times_s["perception"] = max(t_scan - capture, 0.0)   # ICP, fusion, estimation
        self.recorder.scan(pick, scan, [scan.detections[i] for i in keep], self.world.sim.time_s)
        self.perceived = scan.perceived_bed(self.cell)
        return pick

    # -- lines 5-6
    def choose(self, pick: Pick, scan: Any, keep: list[int]) -> Choice | None:
        """Grasps on the fused bed, the target matched to them; the attempt counted at its place.
        Only a ``ready`` detection is a target: the best grasp that matches one (each grasp matched to
        its nearest cap among all the detections, so a grasp on a pin beside a ready cap is passed
        over); the others stay in ``dets``, the master's neighbours."""
        dets = [scan.detections[i] for i in keep]
        t0 = time.perf_counter()
        grasps = self.detector.detect(scan.fusion, dets)
        selection = select_ready(grasps, dets)
        pick.times_s["grasp"] = time.perf_counter() - t0
        if selection is None:
            pick.status, pick.reason = "no grasp", "no grasp candidate matched a ready detected mushroom"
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
        pick.place = place
        with self.world.judging():   # the judge notes the true mushroom aimed at (scoring only)
            pick.true_id = self.world.truth_of(target.apex, TRUTH_MATCH_M)
        self.recorder.grasps(pick, scan, dets, grasps, selection, self.world.sim.time_s)
        return Choice(dets, selection, place, self.held_at.get(place, 0), scan.fusion.points)

    # -- lines 7-9
    def plan(self, pick: Pick, choice: Choice) -> Motion | None:
        """Real2Sim on the perceived bed, MPPI in the master, IK and RRT-Connect for the arm; None
        (and the pick's status) where a step fails."""
        from .motion.pick import UprootPlan, freed_rise_m, grasp_yaw, pick_segments, unmodelled_points
        from .planning.planner import plan_uprooting
        from .real2sim import hand_yaw, scene_from_detections
        from .sim.arm import ArmModel, UnreachableError

        cfg, h, k, world, bed = self.cfg, self.cfg.harvest, pick.index, self.world, self.perceived
        index = choice.selection.mushroom_index
        # Real2Sim, with the yaw the arm can take nearest the grasp's (motion.pick.grasp_yaw)
        yaw = hand_yaw(choice.selection.grasp.orientation)
        master = scene_from_detections(choice.dets, bed, index, yaw)
        spec = master.mushrooms[index]
        # one model of the perceived cell for the yaw and the motion (the target's yaw about its
        # own axis does not change its collision cylinder)
        with ArmModel(cfg, world.base, bed, master.mushrooms) as model:
            try:
                points = None if choice.cloud is None else unmodelled_points(choice.cloud, bed, master.mushrooms)
                yaw, grip_m = grasp_yaw(model, spec, yaw, self.robot.commanded_q, grasp_opening_m(spec),
                                        h.approach_height_m, points)
            except UnreachableError as exc:
                pick.status, pick.reason = "unreachable", str(exc)
                return None
            master = scene_from_detections(choice.dets, bed, index, yaw)
            raised_m = grip_m - grip_height(master.mushrooms[index])
            pick.hold = {"yaw_deg": round(float(np.degrees(yaw)), 2), "grip_height_m": round(grip_m, 6),
                         "raised_mm": round(raised_m * 1e3, 2)}
            if abs(raised_m) > 1e-9:   # raised above a rough casing
                raised = replace(master.mushrooms[index], grip_height_m=grip_m)
                master = Scene(master.bed, tuple(raised if i == index else m for i, m in enumerate(master.mushrooms)))
            master = fragile_neighbours(master, index, cfg)
            target_spec = master.mushrooms[index]
            self.note(f"pick {k + 1}: planning the uprooting of detection {pick.target_detection}")
            t0 = time.perf_counter()
            plan_cfg = planning_config(cfg, choice.held)
            try:
                plan = plan_uprooting(master, index, plan_cfg, seed=self.seed * 1000 + k, workers=self.workers,
                                      record_samples=self.recorder.rec is not None)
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
                duration_s=float(plan.log.t_s[-1]), freed_rise_m=freed_rise_m(plan_cfg),
                detach_t_s=plan.detach_time_s)
            try:
                segments = pick_segments(model, self.robot.commanded_q, uproot, target_spec, cfg,
                                         [s for s in master.mushrooms if s.id != index])
            except UnreachableError as exc:
                pick.times_s["motion"] = time.perf_counter() - t0
                pick.status, pick.reason = "unreachable", str(exc)
                return None
        pick.times_s["motion"] = time.perf_counter() - t0
        self.obstacles = tuple(s for s in master.mushrooms if s.id != index)
        return Motion(plan, uproot, segments, target_spec, master, plan_cfg)

    # -- line 10, and the judge
    def execute(self, pick: Pick, choice: Choice, motion: Motion) -> None:
        """Run the segments in the real world, reading the robot's sensors after the lift and before
        the drop; then judge the pick from its ground truth. An export run hands them to ``PlanOnly``
        (nothing moves, nothing is judged) and counts the place as done."""
        from .robot.executor import ExecutionLog

        world = self.world
        target = choice.dets[choice.selection.mushroom_index]
        log = ExecutionLog()
        # the Cartesian waypoints the uproot's samples follow (a closed loop's re-planned as it went)
        self.waypoints = [] if self.cfg.harvest.uproot_control == "closed-loop" else list(motion.plan.waypoints)
        spec = motion.target_spec
        self.target_info = {"apex_m": [round(float(v), 6) for v in spec.apex],
                            "cap_diameter_m": round(spec.cap_diameter, 6),
                            "opening_m": round(motion.uproot.opening_m, 6)}
        if self.export:
            self.note(f"pick {pick.index + 1}: exporting")
            self.robot.execute(motion.segments, log)
            self._ran(pick, motion.segments, log)
            pick.status, pick.reason = "exported", "planned against the perceived bed and written; not executed"
            self.tried[choice.place] = (self.tried[choice.place][0], self.cfg.harvest.max_attempts)
            return
        before = self.judge_before()
        self.note(f"pick {pick.index + 1}: executing")
        t0 = time.perf_counter()
        world.trace = self.contact_trace(pick)
        try:
            if self.cfg.harvest.uproot_control == "closed-loop":
                executed, marks = self.closed_loop(pick, motion, log)
            else:
                marks = world.execute(motion.segments, log, self.frame, pick.sensed)
                executed = world.as_run   # as commanded: a compliant close moved the hand (robot.world)
        finally:
            trace, world.trace = world.trace, None
        pick.times_s["execute_wall"] = time.perf_counter() - t0
        self._ran(pick, executed, log)
        self.sensed_verdict(pick, target.apex)
        self.judge(pick, log, marks, before)
        self.recorder.outcome(pick, log, marks, motion.uproot, self.cfg.gripper.f_safe_N)
        if trace is not None:
            self.recorder.contacts(pick, trace, marks)
        self.recorder.executed_plan(pick, motion.plan, dict(marks)["uproot"])
        self.note(f"pick {pick.index + 1}: {pick.status}")

    def contact_trace(self, pick: Pick) -> Any:
        """With ``harvest.trace_contacts`` and a run folder, the judge's trace of the true mushroom
        aimed at (``robot.contacts``), else None."""
        if not self.cfg.harvest.trace_contacts or self.recorder.out is None or pick.true_id is None:
            return None
        from .robot.contacts import ContactTrace

        spec = next(m for m in self.truth.mushrooms if m.id == pick.true_id)
        return ContactTrace(pick.true_id, spec.stem_height, spec.cap_height)

    def _ran(self, pick: Pick, executed: list[Any], log: Any) -> None:
        """Book a pick's executed segments: their durations, the arm's time, the uproot's stretch."""
        self.ran += executed
        for seg in executed:
            pick.segments_s[seg.name] = round(pick.segments_s.get(seg.name, 0.0) + seg.duration_s, 3)
        pick.robot_s += log.sim_s
        pick.uproot_stretch = next((round(seg.notes.get("time_stretch", 1.0), 4) for seg in executed
                                    if seg.name == "uproot"), 1.0)
        pick.centred_mm = next((round(seg.notes["centred_mm"], 3) for seg in executed if "centred_mm" in seg.notes),
                               pick.centred_mm)

    def closed_loop(self, pick: Pick, motion: Motion, log: Any) -> tuple[list[Any], list[tuple[str, float]]]:
        """The pick with a closed-loop uproot (``closed_loop``): approach, descent and close as
        planned, the uproot re-planned every control period, then the carry planned from where the
        uproot left the arm. Returns the executed segments and their start times."""
        from .closed_loop import closed_loop_uproot
        from .motion.pick import carry_segments, escape_segments, free_move
        from .sim.arm import ArmModel, UnreachableError

        world, cfg = self.world, self.cfg
        upto = next(i for i, seg in enumerate(motion.segments) if seg.name == "uproot")
        marks = world.execute(motion.segments[:upto], log, self.frame, pick.sensed)
        executed = list(world.as_run)
        marks.append(("uproot", world.sim.time_s))
        target = motion.target_spec
        others = [s for s in motion.master.mushrooms if s.id != target.id]
        with ArmModel(cfg, world.base, self.perceived, motion.master.mushrooms) as model:
            self.note(f"pick {pick.index + 1}: closed-loop uproot")
            rec = closed_loop_uproot(world, model, motion.master, target.id, motion.plan_cfg, cfg,
                                     seed=self.seed * 1000 + pick.index, workers=self.workers, log=log,
                                     frame=self.frame, holds=holds, executed=executed,
                                     warm_start=np.asarray(motion.plan.log.actions))
            pick.closed_loop = rec.to_json()
            pick.times_s["closed_loop"] = rec.wall_s
            try:
                carry = carry_segments(model, rec.q_end, rec.tcp_end, rec.quat_end,
                                       max(rec.grip_end_N, motion.uproot.initial_grip_N), target, cfg, others)
            except UnreachableError as exc:
                pick.closed_loop["carry"] = f"the carry from where the closed loop ended could not be planned: {exc}"
                try:
                    carry = [free_move(model, rec.q_end, PARK_Q, cfg, "park", cfg.gripper.max_opening_m)]
                    carry[0].open_to_m = cfg.gripper.max_opening_m
                except UnreachableError:
                    try:   # straight up out of what the hand touches, then park (motion.pick.escape_segments)
                        carry = escape_segments(model, rec.q_end, rec.tcp_end, rec.quat_end, target, cfg, others)
                        pick.closed_loop["carry"] += "; the arm escaped straight up and parked"
                    except UnreachableError as why:
                        pick.closed_loop["carry"] += f"; the arm could not escape either ({why}): it stays"
                        carry = []
        marks += world.execute(carry, log, self.frame, pick.sensed)
        return executed + world.as_run, marks

    def sensed_verdict(self, pick: Pick, apex: np.ndarray) -> None:
        """The robot's own verdict from its readings (module docstring); the rescan settles a pick
        that came up without its cap."""
        lift, drop = pick.sensed.get("after_lift"), pick.sensed.get("before_drop")
        if drop is not None and holds(drop):
            pick.verdict = "freed and held"
        elif lift is not None and holds(lift):
            pick.verdict = "freed and dropped"
        else:
            pick.verdict = ""
            self.pending.append((pick.index, np.asarray(apex, dtype=float)))

    def judge_before(self) -> dict[int, bool]:
        """The judge's notes before the motion: which roots hold; and a fresh force record."""
        world = self.world
        with world.judging():
            world.take_record()
            return {spec.id: world.attached(spec.id) for spec in self.truth.mushrooms}

    def judge(self, pick: Pick, log: Any, marks: list[tuple[str, float]], attached_before: dict[int, bool]) -> None:
        """The pick's outcome from the real world's ground truth (judging only, never planning)."""
        world = self.world
        with world.judging():
            record = world.take_record()
            if pick.true_id is not None:
                fail = world.failure(pick.true_id)
                if fail is not None and attached_before.get(pick.true_id, False):   # not a loose one's old failure
                    pick.real_detach_s = round(fail.time_s - dict(marks)["uproot"], 4)
            _judge(world, pick, log, record, attached_before, self.cfg)
            for i in pick.collateral_detached:
                pick.collateral_during[i] = _segment_at(marks, record.detach_time_s.get(i, 0.0))
            pick.grip_peak_during = {i: _segment_at(marks, t) for i, t in record.peak_time_s.items()}

    # -- the run's records
    def checkpoint(self, wall_s: float) -> None:
        """A pick is finished: its records, and the run's summary, report and resume record, now."""
        if self.current is not None and self.ran:
            if not self.export:    # what a resume replays; an export ran nothing
                self.recorder.executed(self.current, self.ran)
            self.recorder.trajectory(self.current, self.ran, self.waypoints, self.cfg, self.target_info)
        self.current, self.ran = None, []
        self.finished = len(self.picks)
        self.recorder.checkpoint(self, self.result("running", wall_s).summary())

    def interrupted(self, wall_s: float) -> None:
        """The run was stopped: the records of its finished picks stay; the summary says so. The
        resume record stays the last finished pick's: the world, the attempts and the pending
        verdicts may be part-way through the pick that was stopped."""
        self.picks = self.picks[:self.finished]
        summary = self.recorder.summary if self.recorder.summary is not None else \
            self.result("running", wall_s).summary()
        again = "run it again" if self.export else "resume with harvest --resume"
        summary.update({"end_reason": f"interrupted after {self.finished} picks ({again})",
                        "wall_s": wall_s})
        self.recorder.checkpoint(self, summary, resume_record=False)

    def record(self) -> dict[str, Any]:
        """What ``resume_harvest`` needs to go on: the bed, configuration and seed, the finished
        picks, the record of attempts and the robot's pending verdicts; and where the mushrooms
        stood after the last pick (the judge's, to check that the replay got there too)."""
        with self.world.judging():
            apexes = {int(i): a.tolist() for i, a in self.world.apexes().items()}
        return {"format": 1, "scene": self.scene.to_dict(), "config": self.cfg.to_dict(), "seed": self.seed,
                "executor": "export" if self.export else "sim", "video": self.video,
                "picks": [p.to_json() for p in self.picks[:self.finished]],
                "tried": [[p.tolist(), n] for p, n in self.tried], "held_at": self.held_at,
                "pending": [[i, a.tolist()] for i, a in self.pending], "apexes_after": apexes,
                "sim_time_s": self.world.sim.time_s,
                "wall_s": self.recorder.summary["wall_s"] if self.recorder.summary else 0.0}

    def replay(self) -> float:
        """Bring a fresh loop to where the recorded run stopped: replay each finished pick's executed
        segments into the real world, restore the record of attempts; raise where the replayed world
        does not match the record. Returns the wall time the recorded run had taken (s)."""
        from .robot.executor import ExecutionLog

        assert self.recorder.out is not None
        record = read_resume(self.recorder.out)
        self.picks = [Pick.from_json(p) for p in record["picks"]]
        for pick in self.picks:
            if "executed" in pick.files:
                self.note(f"resuming: replaying pick {pick.index + 1}")
                with self.world.judging():
                    self.world.take_record()
                self.world.execute(self.recorder.load_executed(pick), ExecutionLog(), self.frame)
        with self.world.judging():
            self.world.take_record()
            apexes = self.world.apexes()
        worst = max((float(np.linalg.norm(apexes[int(i)] - np.asarray(a))) for i, a in record["apexes_after"].items()),
                    default=0.0)
        if worst > 1e-6 or abs(self.world.sim.time_s - record["sim_time_s"]) > 1e-9:
            raise ConfigError(f"{self.recorder.out}: the replayed picks did not bring the bed back to where the record "
                              f"left it (a mushroom {worst * 1e3:.3f} mm away): the code or the engine changed since")
        self.finished = len(self.picks)
        self.tried = [(np.asarray(p, dtype=float), int(n)) for p, n in record["tried"]]
        self.held_at = {int(k): int(v) for k, v in record["held_at"].items()}
        self.pending = [(int(i), np.asarray(a, dtype=float)) for i, a in record["pending"]]
        return float(record["wall_s"])

    def result(self, end_reason: str, wall_s: float) -> HarvestResult:
        """The run's verdict, per true mushroom."""
        f_safe = self.cfg.gripper.f_safe_N
        peak: dict[int, float] = {}
        over: dict[int, float] = {}
        for p in self.picks:
            for mid, f in p.grip_peaks_N.items():
                peak[mid] = max(peak.get(mid, 0.0), f)
            for mid, t in p.grip_over_f_safe_s.items():
                over[mid] = over.get(mid, 0.0) + t
        torn = set().union(*(p.collateral_detached for p in self.picks))
        disturbed = set().union(*(p.disturbed for p in self.picks))
        h = self.cfg.harvest
        mushrooms = []
        with self.world.judging():
            for spec in self.truth.mushrooms:
                f = peak.get(spec.id, 0.0)
                attached = self.world.attached(spec.id)
                mushrooms.append({"id": spec.id, "harvested": self.world.in_bin(spec.id),
                                  "cap_diameter_m": round(spec.cap_diameter, 5),
                                  "small": bool(spec.cap_diameter < h.min_cap_diameter_m),
                                  "attached": attached,
                                  # moved beyond harvest.disturbed_mm: after a pick of another (the
                                  # judge's), or where it stands at the end
                                  "disturbed": bool(attached and (spec.id in disturbed or
                                                                  self.world.apex_shift_mm(spec.id) > h.disturbed_mm)),
                                  "peak_grip_force_N": round(f, 4), "over_f_safe_s": round(over.get(spec.id, 0.0), 4),
                                  "bruised": bool(f > f_safe),
                                  "attempts": sum(1 for p in self.picks if p.true_id == spec.id),
                                  "collateral": spec.id in torn})
        ok = sum(1 for m in mushrooms if m["harvested"] and not m["bruised"])
        return HarvestResult(self.scene, self.truth, self.picks, mushrooms, len(torn),
                             ok / len(mushrooms) if mushrooms else 0.0, wall_s, end_reason, self.frames,
                             "export" if self.export else "sim")


def _segment_at(marks: list[tuple[str, float]], t_s: float) -> str:
    """The segment running at simulation time ``t_s`` (``marks``: each segment's start)."""
    return next((name for name, t in reversed(marks) if t < t_s), "?")


def holds(reading: dict[str, Any]) -> bool:
    """The hand holds a cap: its fingers stopped apart, both fingertip sensors loaded."""
    return reading["width_mm"] * 1e-3 > HELD_WIDTH_M and min(reading["finger_force_N"]) > TOUCH_N


def planning_config(cfg: Config, held: int = 0) -> Config:
    """The master's configuration: the target planned against a root stronger than any the spread
    draws (``harvest.plan_yield_factor`` = 1.5, more than the spread's 1.2 because softer roots
    also held plans made for the identified S_y), a stronger one again for each earlier pick at
    this place whose root held (``retry_yield_gain``), and the most slippery cap
    (``- friction_spread``): a plan that tears that root out and holds that cap on the way up
    should do so for the mushrooms the spread draws. Its grip stays under
    ``harvest.plan_force_margin`` f_safe (C_force's threshold, ``cost.force_margin``): executed in
    the real world, a squeeze rises for a 1 ms step up to ~20% above its command (a root that
    fails, a contact that comes or goes), and the judge counts a bruise at any step above f_safe."""
    from .robot.world import MIN_CAP_FRICTION

    h = cfg.harvest
    factor = h.plan_yield_factor * h.retry_yield_gain ** held
    return cfg.replace(mushroom={
        "yield_stress_Pa": cfg.mushroom.yield_stress_Pa * factor,
        "cap_lateral_friction": max(MIN_CAP_FRICTION, cfg.mushroom.cap_lateral_friction - h.friction_spread)},
        cost={"force_margin": h.plan_force_margin})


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


def _judge(world: Any, pick: Pick, log: Any, record: Any, attached_before: dict[int, bool], cfg: Config) -> None:
    """The pick's status from the ground truth (inside ``world.judging()``) and the judge's force
    and failure ``record`` of the pick."""
    tid = pick.true_id
    pick.grip_peaks_N = {i: round(f, 4) for i, f in record.peak_grip_N.items()}
    pick.grip_over_f_safe_s = {i: round(t, 4) for i, t in record.over_f_safe_s.items()}
    pick.max_tracking_error_rad = log.max_tracking_error_rad
    if tid is None:
        pick.status, pick.reason = "no mushroom there", "the target detection matched no mushroom in the bed"
        return
    pick.detached = not world.attached(tid)
    pick.harvested = world.in_bin(tid)
    pick.peak_grip_force_N = round(record.peak_grip_N.get(tid, 0.0), 4)
    pick.collateral_detached = [i for i in record.detached if i != tid and attached_before.get(i, False)]
    pick.disturbed = [i for i, held in attached_before.items()
                      if i != tid and held and world.attached(i) and world.apex_shift_mm(i) > cfg.harvest.disturbed_mm]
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
