"""Issue 7: one whole pick through Algorithm 1, end to end, and the harvest commands' errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mushroom_harvest.config import Config, ConfigError
from mushroom_harvest.scene import Scene, generate_bed

CFG = Config()


def _small_bed() -> Scene:
    return generate_bed(1, 11, cluster_probability=0.0)


def _mechanics_bed() -> Scene:
    """Two separate caps of 35-45 mm, for the tests of the loop's mechanics (export, park) with a
    16 x 10 planner. Not a 54 mm cap: with so few samples, under the loop's grip margin
    (``harvest.plan_force_margin``) its plan ends before the cap is up and with the hand too low to
    lift (refused as unreachable, and re-planned in a run), which these tests are not about; the
    harvest benchmark's 60 x 20 plans and the demo harvest such caps."""
    return generate_bed(2, 4, cluster_probability=0.0, cap_diameter_m=(0.035, 0.045))


@pytest.mark.slow
def test_one_whole_pick_end_to_end(tmp_path) -> None:
    """Scan -> detect -> grasp -> select -> Real2Sim -> MPPI -> IK/RRT -> execute -> drop -> rescan,
    on a one-mushroom bed with true parameters perturbed; judged by the real world's ground truth."""
    from mushroom_harvest.pipeline import harvest
    from mushroom_harvest.report.recording import summarize

    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10}, harvest={"trace_contacts": True})
    result = harvest(_small_bed(), cfg, seed=0, out=tmp_path, workers=1, rerun=tmp_path / "run.rrd")
    s = result.summary()
    rec = summarize(tmp_path / "run.rrd")        # read back with Rerun's own reader
    for entity in ("/world/scan/cloud", "/world/detections/apex", "/world/grasps/chosen", "/world/real/hand",
                   "/world/real/arm", "/world/plan/pick_01/samples", "/world/plan/pick_01/tcp",
                   "/plots/real/finger_0_N", "/plots/grip/grip_N", "/plots/cost/total"):
        assert entity in rec.entities, entity
    lo, hi = rec.time_range()                    # one timeline, simulated seconds: the whole run
    assert lo < 0.5 and hi >= result.picks[0].robot_s
    assert len(s["mushrooms"]) == 1
    m = s["mushrooms"][0]
    assert m["harvested"], s["pick_log"]
    assert not m["bruised"] and m["peak_grip_force_N"] > 0.5   # it was gripped, below f_safe
    assert s["end_reason"] == "no mushroom left to pick"        # the rescan found the bed empty
    first = s["pick_log"][0]
    assert first["plan"]["detached"] and first["robot_s"] > 1.0
    assert first["plan"]["reached_goal"]   # the master carried the freed cap to its goal
    assert (tmp_path / "pick_01" / "plan.png").exists() and (tmp_path / "pick_01" / "scan.png").exists()
    json.dumps(s, default=float)
    # what ran is what a robot stack gets: 1 kHz, at rest at every join, within all four limits
    assert_runnable(tmp_path / "pick_01" / "trajectory.json", first["robot_s"])
    cycle = s["cycle_per_mushroom_s"]
    assert cycle["arm_motion"] == pytest.approx(first["robot_s"], abs=1e-3)
    assert sum(cycle["arm_motion_split"].values()) == pytest.approx(cycle["arm_motion"], abs=0.01)
    assert_contact_trace(tmp_path, first)


def assert_contact_trace(run, pick: dict) -> None:
    """The judge's contact trace of a harvested pick on a flat bed (``harvest.trace_contacts``):
    its finger forces peak where the judge's record does; the root fails when the judge says; in
    the lift both fingers hold the cap on its rim band (heights above the underside within the
    band, normals square to the axis), the grip at the band's middle having put them there."""
    from mushroom_harvest.mushroom.geometry import margin_height
    from mushroom_harvest.robot.contacts import load_trace

    assert (run / pick["files"]["contacts_plot"]).stat().st_size > 0
    tr = load_trace(run / pick["files"]["contacts"])
    assert tr["mushroom_id"] == pick["true_id"]
    both = tr["left_force_N"] + tr["right_force_N"]
    assert both.max() == pytest.approx(pick["peak_grip_force_N"], abs=2e-3)
    marks = tr["marks"]
    freed = tr["t_s"][np.flatnonzero(tr["attached"] < 0.5)[0]]
    assert freed == pytest.approx(marks["uproot"] + pick["real_detach_s"], abs=2e-3)
    lift = (tr["t_s"] > marks["lift"]) & (tr["t_s"] < marks["retreat"])
    assert lift.sum() > 100
    band = margin_height(tr["cap_height_m"])
    for side in ("left", "right"):
        assert (tr[f"{side}_force_N"][lift] > 0.1).all(), side
        assert tr[f"{side}_low_m"][lift].min() > -5e-4 and tr[f"{side}_high_m"][lift].max() < band + 5e-4, side
        assert np.abs(tr[f"{side}_normal_along_axis"][lift]).max() < 0.15, side


def assert_runnable(path, robot_s: float | None = None, waypoints: bool = True) -> dict:
    """A pick's trajectory.json loads with the robot adapter's checks (format, 7 joints, 1 kHz spacing,
    each segment at rest at both ends and starting where the last ended) and is within the Panda's
    position, velocity, acceleration and jerk limits by finite differences of its samples."""
    from mushroom_harvest.robot.franka import check_limits, load_trajectory

    traj = load_trajectory(path)
    assert check_limits(traj) == []
    doc = json.loads(path.read_text())
    assert doc["sample_dt_s"] == 0.001 and doc["target"]["cap_diameter_m"] > 0.02
    assert bool(doc["uproot_waypoints"]) == waypoints
    names = [seg["name"] for seg in doc["segments"]]
    assert "uproot" in names and names[-1] == "drop"
    if robot_s is not None:   # the file holds the whole motion the arm made
        total = sum(seg["t_s"][-1] + seg["hold_s"] for seg in doc["segments"])
        assert total == pytest.approx(robot_s, abs=2e-3)
    return doc


@pytest.mark.slow
def test_export_plans_every_mushroom_of_one_scan_and_runs_nothing(tmp_path) -> None:
    """--executor export: each detected mushroom planned in turn from where the last pick left the arm,
    each pick's trajectory.json runnable, and the real bed untouched (nothing was executed)."""
    from mushroom_harvest.pipeline import harvest

    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10})
    scene = _mechanics_bed()
    result = harvest(scene, cfg, seed=0, out=tmp_path, workers=1, executor="export")
    s = result.summary()
    assert [p["status"] for p in s["pick_log"]] == ["exported", "exported"], s["pick_log"]
    assert s["executor"] == "export" and s["end_reason"] == "every detected mushroom planned: 2 exported"
    assert not list(tmp_path.rglob("executed.npz"))      # nothing ran, nothing to replay
    docs = [assert_runnable(tmp_path / f"pick_0{i}" / "trajectory.json") for i in (1, 2)]
    last = np.asarray(docs[0]["segments"][-1]["q_rad"][-1])
    assert np.allclose(docs[1]["segments"][0]["q_rad"][0], last, atol=1e-9)   # the second starts there
    assert all(d["gripper"]["grasp_speed_m_s"] == cfg.harvest.grasp_speed_m_s for d in docs)   # the close's timing
    assert not any(m["harvested"] for m in s["mushrooms"])
    with pytest.raises(ConfigError, match="cannot be exported"):   # it re-plans from sensing: nothing to export
        harvest(scene, cfg.replace(harvest={"uproot_control": "closed-loop"}), executor="export")
    from mushroom_harvest.pipeline import resume_harvest

    with pytest.raises(ConfigError, match="ran nothing to resume"):
        resume_harvest(tmp_path)


@pytest.mark.slow
def test_a_park_before_the_scan_joins_the_next_pick_smoothly_and_replays(tmp_path) -> None:
    """harvest.scan_from = park: the arm parks out of view before the second scan; that pick's file
    starts with the park and goes on from its last commanded sample (no jump the robot would refuse),
    and the run's executed motion, parks included, replays to the same bed."""
    from mushroom_harvest.pipeline import HarvestLoop, RunRecorder, harvest

    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10}, harvest={"scan_from": "park"})
    scene = _mechanics_bed()
    s = harvest(scene, cfg, seed=0, out=tmp_path, workers=1).summary()
    assert len(s["pick_log"]) >= 2, s["pick_log"]
    second = s["pick_log"][1]
    doc = assert_runnable(tmp_path / "pick_02" / "trajectory.json", second["robot_s"])
    assert doc["segments"][0]["name"] == "park" and second["segments_s"]["park"] > 0.5
    assert "park" not in s["pick_log"][0]["segments_s"]      # the run starts parked
    with HarvestLoop(scene, cfg, 0, RunRecorder(tmp_path), None, 1, False) as again:
        again.replay()                             # raises if the replayed bed differs from the record


def test_the_master_is_the_worst_case_of_the_identified_spread() -> None:
    """Target: the strongest root and the most slippery cap the spread allows (so the plan tears
    it out and holds it for any true values); neighbours: the weakest, stiffest roots (no true
    neighbour's root is weaker or stiffer than its stand-in in the master)."""
    from mushroom_harvest.pipeline import fragile_neighbours, planning_config
    from mushroom_harvest.robot.world import perturb_materials

    cfg, h, m = CFG, CFG.harvest, CFG.mushroom
    bed = generate_bed(6, 3)
    target = bed.mushrooms[2].id
    plan_cfg = planning_config(cfg)
    master = fragile_neighbours(bed, target, cfg)
    tgt = master.by_id(target).material_config(plan_cfg.mushroom)
    assert tgt.yield_stress_Pa == pytest.approx(m.yield_stress_Pa * h.plan_yield_factor)
    assert tgt.cap_lateral_friction == pytest.approx(m.cap_lateral_friction - h.friction_spread)
    assert planning_config(cfg, held=1).mushroom.yield_stress_Pa == pytest.approx(
        m.yield_stress_Pa * h.plan_yield_factor * h.retry_yield_gain)
    neighbours = [s.material_config(plan_cfg.mushroom) for s in master.mushrooms if s.id != target]
    assert len(neighbours) == 5
    truths = [s.material_config(m) for seed in range(20) for s in perturb_materials(bed, cfg, seed).mushrooms]
    for n in neighbours:   # at or beyond every true value the spread draws
        assert n.yield_stress_Pa <= min(t.yield_stress_Pa for t in truths)
        assert n.young_modulus_Pa >= max(t.young_modulus_Pa for t in truths)
    assert tgt.yield_stress_Pa >= max(t.yield_stress_Pa for t in truths)
    assert tgt.cap_lateral_friction <= min(t.cap_lateral_friction for t in truths)


@pytest.mark.slow
def test_the_loops_plan_grips_a_large_cap_under_its_force_margin() -> None:
    """The demo's 54 mm cap needs a squeeze near f_safe; planned for the real world (whose 1 ms
    contact transients rise ~20% above a steady squeeze) its grip stays under
    ``harvest.plan_force_margin`` f_safe and the plan still tears the root out, where the paper's
    threshold (f_safe itself) lets the grip climb above that margin."""
    from mushroom_harvest.evaluate import demo_scene
    from mushroom_harvest.pipeline import fragile_neighbours, planning_config
    from mushroom_harvest.planning.planner import plan_uprooting

    bed = demo_scene()
    large = max(range(len(bed.mushrooms)), key=lambda i: bed.mushrooms[i].cap_diameter)
    assert bed.mushrooms[large].cap_diameter > 0.05
    master = fragile_neighbours(bed, bed.mushrooms[large].id, CFG)
    margin_N = CFG.harvest.plan_force_margin * CFG.gripper.f_safe_N
    loop = plan_uprooting(master, large, planning_config(CFG), seed=0, workers=1)
    paper = plan_uprooting(master, large, planning_config(CFG).replace(cost={"force_margin": 1.0}), seed=0, workers=1)
    assert loop.detached and paper.detached
    assert loop.peak_grip_force_N <= 1.02 * margin_N
    assert paper.peak_grip_force_N > 1.02 * margin_N


def test_a_loose_mushroom_is_judged_as_itself_until_it_is_in_the_bin() -> None:
    """A root that failed on a pick whose mushroom then fell from the hand leaves it lying in the
    bed; the camera sees it and a later pick may bin it. The judge must name it (not "no mushroom
    there") and say it was loose, and must never name one already in the bin."""
    from types import SimpleNamespace

    from mushroom_harvest.pipeline import TRUTH_MATCH_M, Pick, _judge
    from mushroom_harvest.robot.world import RealWorld, TruthRecord

    def judged(world: RealWorld, mushroom_id: int, before: dict[int, bool]) -> Pick:
        pick = Pick(index=1, detections=1, true_id=mushroom_id)
        log = SimpleNamespace(max_tracking_error_rad=0.0)
        _judge(world, pick, log, TruthRecord(peak_grip_N={mushroom_id: 2.0}), before, CFG)
        return pick

    bed = generate_bed(2, 4, cluster_probability=0.0)
    with RealWorld(bed, CFG) as world, world.judging():
        a, b = world.sim.mushrooms

        def truth_of(apex: np.ndarray) -> int | None:
            return world.truth_of(apex, TRUTH_MATCH_M)

        assert truth_of(a.apex()) == a.spec.id and truth_of(b.apex()) == b.spec.id
        a.detach()
        world.sim.settle(0.3)
        assert not world.attached(a.spec.id) and not world.in_bin(a.spec.id)
        assert truth_of(a.apex()) == a.spec.id          # loose in the bed: still itself
        assert truth_of(a.apex() + np.array([0.05, 0.0, 0.0])) in (None, b.spec.id)
        loose_before = {a.spec.id: False, b.spec.id: True}
        assert judged(world, a.spec.id, {a.spec.id: True, b.spec.id: True}).status == "lost"   # its own pick
        missed = judged(world, a.spec.id, loose_before)     # a later pick that left it lying
        assert missed.status == "lost" and "lying loose" in missed.reason
        drop = world.bin_centre + np.array([0.0, 0.0, 0.02])
        world.world.p.resetBasePositionAndOrientation(a.body.uid, drop.tolist(), [0, 0, 0, 1])
        assert world.in_bin(a.spec.id)
        binned = judged(world, a.spec.id, loose_before)
        assert binned.status == "harvested" and "lying loose" in binned.reason
        assert truth_of(a.apex()) is None                # binned: no longer a target


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_a_cap_released_over_the_bin_is_in_it_while_it_still_falls() -> None:
    """The judge looks at a pick right after the drop's wait, when a cap let go 0.2 m above the bin
    is still in the air: falling inside the walls it counts as in the bin (and lands there); one
    falling beside the bin, or held still above it, does not."""
    from mushroom_harvest.robot.world import RealWorld

    bed = generate_bed(1, 4)
    with RealWorld(bed, CFG) as world, world.judging():
        m = world.sim.mushrooms[0]
        m.detach()
        p = world.world.p
        mid = m.spec.id

        def release(offset_m: tuple[float, float, float]) -> None:
            p.resetBasePositionAndOrientation(m.body.uid, (world.bin_centre + offset_m).tolist(), [0, 0, 0, 1])
            p.resetBaseVelocity(m.body.uid, [0, 0, 0], [0, 0, 0])

        release((0.0, 0.0, 0.2))
        assert not world.in_bin(mid)          # at rest 0.2 m above the bin: not yet in it
        world.sim.settle(0.1)
        assert world.in_bin(mid)              # falling into it
        world.sim.settle(0.6)
        assert world.in_bin(mid)              # and there it lies
        assert m.apex()[2] < world.bin_centre[2] + 0.05
        release((0.0, 0.09, 0.2))             # over the wall's far side: falls beside the bin
        world.sim.settle(0.1)
        assert not world.in_bin(mid)
        world.sim.settle(0.6)
        assert not world.in_bin(mid)


def test_cli_rejects_bad_input_in_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("bed: {size: [0.3]}\nmushrooms: []\n")
    r = _run("harvest", "--scene", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "bed.size" in r.stderr
    r = _run("eval", "--min-mushrooms", "8", "--max-mushrooms", "5", "--out", str(tmp_path))
    assert r.returncode == 2 and "min-mushrooms" in r.stderr


@pytest.mark.slow
def test_a_root_that_cannot_fail_is_tried_max_attempts_times_then_skipped(tmp_path) -> None:
    """The documented retry rule: a place is attempted harvest.max_attempts times, then skipped."""
    from dataclasses import replace

    from mushroom_harvest.pipeline import harvest

    scene = _small_bed()
    strong = replace(scene.mushrooms[0], material={"yield_stress_Pa": 1e8})
    cfg = CFG.replace(mppi={"samples": 8, "horizon": 6, "time_limit_s": 0.2},
                      mushroom={"yield_stress_Pa": 1e8}, harvest={"max_attempts": 2})
    result = harvest(replace(scene, mushrooms=(strong,)), cfg, seed=1, workers=1)
    s = result.summary()
    assert [p["status"] for p in s["pick_log"]] == ["plan failed", "plan failed"]
    assert s["end_reason"] == "only skipped mushrooms left"
    assert s["mushrooms"][0]["attempts"] == 2 and not s["mushrooms"][0]["harvested"]


@pytest.mark.slow
def test_a_run_stopped_after_its_first_pick_keeps_its_records_and_resumes(tmp_path) -> None:
    """SIGTERM (what a process manager sends) once a pick has been executed: one line, exit code
    143, no traceback; the summary, the pick log and the report hold the finished picks;
    ``--resume`` replays their motion into a fresh world (checked against the record) and finishes
    the bed."""
    import signal
    import time

    bed, run = tmp_path / "bed.yaml", tmp_path / "run"
    generate_bed(2, 5).save(bed)
    (tmp_path / "cfg.yaml").write_text("mppi: {samples: 16, horizon: 10}\n")
    cmd = [sys.executable, "-m", "mushroom_harvest.cli", "harvest", "--scene", str(bed), "--config",
           str(tmp_path / "cfg.yaml"), "--seed", "1", "--workers", "1", "--no-video", "--out", str(run)]

    def executed() -> bool:
        try:
            record = json.loads((run / "resume.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return False
        return any("executed" in p["files"] for p in record["picks"])

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not executed() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "Traceback" not in err and "Error" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("stopped by SIGTERM") and f"--resume {run}" in last
    stopped = json.loads((run / "summary.json").read_text())
    n = stopped["picks"]
    assert n >= 1 and stopped["end_reason"].startswith("interrupted") and len(stopped["pick_log"]) == n
    assert any(p["files"].get("executed") for p in stopped["pick_log"])
    assert f"Pick {n}" in (run / "report.html").read_text()
    made = json.loads((run / "run.json").read_text())      # how the run was made, stopped or not
    assert made["status"] == "stopped" and made["config"]["mppi"]["samples"] == 16 and made["options"]["seed"] == 1
    r = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", "harvest", "--resume", str(run),
                        "--workers", "1", "--no-video"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    done = json.loads((run / "summary.json").read_text())
    assert not done["end_reason"].startswith("interrupted") and done["picks"] >= n
    assert done["pick_log"][:n] == stopped["pick_log"]
    assert done["wall_s"] > stopped["wall_s"]
    made = json.loads((run / "run.json").read_text())
    assert made["status"] == "completed" and made["previous"][0]["status"] == "stopped"
    assert made["config"] == made["previous"][0]["config"]   # the resume ran with the record's configuration
    # redo-pick: the last pick again, in a fresh world that replays the ones before it; judge-only
    # settings (what counts as disturbed, the contact trace) must reach the redo's configuration and
    # leave the pick as it was
    last = done["picks"]
    assert last >= 2
    r = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", "redo-pick", str(run), "--pick", str(last),
                        "--out", str(tmp_path / "redo"), "--workers", "1", "--set", "harvest.disturbed_mm=4",
                        "--set", "harvest.trace_contacts=true"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    redone = json.loads((tmp_path / "redo" / "summary.json").read_text())["pick_log"]
    assert len(redone) == last and redone[:last - 1] == done["pick_log"][:last - 1]
    for key in ("true_id", "status", "hold", "peak_grip_force_N", "real_detach_s"):
        assert redone[-1][key] == done["pick_log"][last - 1][key], key
    assert (tmp_path / "redo" / redone[-1]["files"]["contacts"]).is_file()
    assert "contacts" not in done["pick_log"][last - 1]["files"]   # off by default
    assert json.loads((tmp_path / "redo" / "resume.json").read_text())["config"]["harvest"]["disturbed_mm"] == 4
    assert f"pick {last} as recorded: {done['pick_log'][last - 1]['status']}" in r.stdout


def test_a_stop_mid_pick_keeps_the_last_finished_picks_resume_record(tmp_path) -> None:
    """Stopped part-way through a pick (its attempt counted, the world moved), the run keeps the
    resume record of its last finished pick, so that a resume replays to a bed that matches it."""
    from mushroom_harvest.pipeline import RESUME_FILE, HarvestLoop, Pick, RunRecorder

    with HarvestLoop(_small_bed(), CFG, 0, RunRecorder(tmp_path), None, 1, False) as loop:
        loop.checkpoint(1.0)                           # as after the last finished pick
        before = (tmp_path / RESUME_FILE).read_text()
        loop.picks.append(Pick(index=0, detections=1))  # a pick under way ...
        loop.tried.append((np.zeros(3), 1))            # ... that counted its attempt ...
        loop.world.settle(0.05)                        # ... and moved the world
        loop.interrupted(2.0)
        assert (tmp_path / RESUME_FILE).read_text() == before
        s = json.loads((tmp_path / "summary.json").read_text())
        assert s["picks"] == 0 and s["end_reason"].startswith("interrupted") and s["wall_s"] == 2.0


def test_resume_takes_no_other_configuration(tmp_path) -> None:
    r = _run("harvest", "--resume", str(tmp_path), "--set", "mppi.samples=8")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--set" in r.stderr
