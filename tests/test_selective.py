"""Issue 19 part 4: selective harvesting. Only ready mushrooms are picked; pins and small buttons are
left standing, neighbours in the master; the summary counts what became of them."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from mushroom_harvest.config import Config
from mushroom_harvest.scene import MushroomSpec, Scene, generate_bed

CFG = Config()
THRESHOLD = CFG.harvest.min_cap_diameter_m


def _entry(i: int, small: bool, harvested: bool = False, attached: bool = True, disturbed: bool = False,
           collateral: bool = False) -> dict:
    """One mushroom of ``HarvestLoop.result``'s list, as the judge writes it."""
    return {"id": i, "harvested": harvested, "cap_diameter_m": 0.02 if small else 0.04, "small": small,
            "attached": attached, "disturbed": disturbed, "peak_grip_force_N": 0.0, "over_f_safe_s": 0.0,
            "bruised": False, "attempts": 0, "collateral": collateral}


def _summary(mushrooms: list[dict]) -> dict:
    from mushroom_harvest.pipeline import HarvestResult

    bed = generate_bed(1, 11, cluster_probability=0.0)
    torn = sum(m["collateral"] for m in mushrooms)
    return HarvestResult(bed, bed, [], mushrooms, torn, 0.0, 1.0, "test").summary()


def test_the_summary_counts_small_mushrooms_left_disturbed_and_torn_out() -> None:
    """Small ones: one untouched, one pushed, three whose root failed (torn out picking another,
    harvested by mistake, detached and lying); the ready ones count apart from them."""
    from mushroom_harvest.report.harvest import report_html

    ms = [_entry(0, False, harvested=True, attached=False), _entry(1, False, attached=True, disturbed=True),
          _entry(2, True), _entry(3, True, disturbed=True),
          _entry(4, True, attached=False, collateral=True), _entry(5, True, harvested=True, attached=False),
          _entry(6, True, attached=False)]
    s = _summary(ms)
    assert (s["left_standing"], s["small_disturbed"], s["small_torn_out"], s["small_total"]) == (1, 1, 3, 5)
    assert (s["ready_total"], s["ready_harvested"], s["ready_harvest_rate"]) == (2, 1, 0.5)
    assert s["harvested"] == 2 and s["harvest_rate"] == pytest.approx(2 / 7)   # the old keys keep their meaning
    page = report_html(s)
    assert "1 of 2 ready mushrooms harvested" in page
    assert "1 left standing, 1 disturbed, 3 torn out" in page


def test_a_bed_of_ready_mushrooms_keeps_its_numbers() -> None:
    """No small mushroom (the demo bed: caps 36-54 mm): the ready counts are the old ones, no small
    counted, and the report has no selective line."""
    from mushroom_harvest.report.harvest import report_html

    ms = [_entry(0, False, harvested=True, attached=False), _entry(1, False), _entry(2, False, disturbed=True)]
    s = _summary(ms)
    assert s["ready_total"] == len(ms) and s["ready_harvested"] == s["harvested"] == 1
    assert s["ready_harvest_rate"] == s["harvest_rate"]
    assert s["small_total"] == s["left_standing"] == s["small_disturbed"] == s["small_torn_out"] == 0
    assert "Selective harvest" not in report_html(s)


def test_the_judge_scores_each_small_mushroom_from_the_real_world(tmp_path) -> None:
    """The loop's result on a real world where one pin stands untouched, one was pushed more than
    harvest.disturbed_mm and one's root failed: the summary tells them apart by their true sizes."""
    from mushroom_harvest.pipeline import HarvestLoop, RunRecorder

    bed = generate_bed(1, 3, pins=3, cluster_probability=0.0)
    small = [m.id for m in bed.mushrooms if m.cap_diameter < THRESHOLD]
    assert len(small) == 3 and len(bed.mushrooms) == 4
    with HarvestLoop(bed, CFG, 0, RunRecorder(None), None, 1, False) as loop:
        with loop.world.judging():
            pushed = loop.world.sim.mushroom(small[1])
            loop.world.rest_apex[small[1]] = pushed.apex() + np.array([0.0, 0.001 + CFG.harvest.disturbed_mm * 1e-3,
                                                                       0.0])
            loop.world.sim.mushroom(small[2]).detach()
        s = loop.result("test", 0.0).summary()
    by_id = {m["id"]: m for m in s["mushrooms"]}
    assert [by_id[i]["small"] for i in small] == [True] * 3 and s["ready_total"] == 1
    assert by_id[small[1]]["disturbed"] and not by_id[small[0]]["disturbed"]
    assert not by_id[small[2]]["attached"]
    assert (s["left_standing"], s["small_disturbed"], s["small_torn_out"]) == (1, 1, 1)


def test_only_a_ready_detection_is_a_target() -> None:
    """The best grasp lies on a button beside a ready cap: it is passed over (even though it is within
    the ready cap's reach too), the ready one is chosen; with no ready detection, no target."""
    from mushroom_harvest.grasping.grasp import Grasp
    from mushroom_harvest.perception.estimate import Detection, mark_ready
    from mushroom_harvest.pipeline import select_ready

    up = np.array([0.0, 0.0, 1.0])
    ready_cap = Detection(np.array([0.0, 0.0, 0.05]), up, 0.045, 0.018, 0.9, 500)
    button = Detection(np.array([0.03, 0.0, 0.03]), up, 0.020, 0.010, 0.9, 200)
    dets = mark_ready([ready_cap, button], THRESHOLD)
    assert [d.ready for d in dets] == [True, False]
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    on_button = Grasp(np.array([0.021, 0.0, 0.025]), quat, 0.03, 0.95)   # 9 mm from the button, 21 from the cap
    on_cap = Grasp(np.array([0.002, 0.0, 0.04]), quat, 0.05, 0.6)
    sel = select_ready([on_button, on_cap], dets)
    assert sel is not None and sel.mushroom_index == 0 and sel.grasp_index == 1
    assert select_ready([on_button, on_cap], [dets[1]]) is None
    assert select_ready([on_button], dets) is None      # the only grasp is the button's


def _bed_with_a_button() -> tuple[Scene, int, int]:
    """The one-mushroom bed of tests/test_harvest.py and a 28 mm button 6 cm from it (a lone button below
    ~26 mm is not found on every scan, and the rescan must see it)."""
    bed = generate_bed(1, 11, cluster_probability=0.0)
    big = bed.mushrooms[0]
    dx = -0.06 if big.position[0] > 0.0 else 0.06      # towards the bed's middle
    pos = (big.position[0] + dx, big.position[1], bed.bed.casing_height)
    button = MushroomSpec(id=big.id + 1, position=pos, orientation=(0.0, 0.0, 0.0, 1.0), cap_diameter=0.028,
                          cap_height=0.014, stem_diameter=0.009, stem_height=0.02)
    return replace(bed, mushrooms=(big, button)), big.id, button.id


@pytest.mark.slow
def test_the_loop_picks_the_ready_one_and_leaves_the_button_standing(tmp_path) -> None:
    """A ready mushroom and a button 6 cm away: every pick aims at the ready one, the button is in
    each pick's master (a neighbour, not a target), and the run ends with it standing."""
    from mushroom_harvest.pipeline import harvest

    scene, big, button = _bed_with_a_button()
    cfg = CFG.replace(mppi={"samples": 16, "horizon": 10})
    notes: list[str] = []
    result = harvest(scene, cfg, seed=0, out=tmp_path, workers=1, progress=notes.append)
    s = result.summary()
    log = s["pick_log"]
    assert log and all(p["true_id"] == big for p in log), log
    assert all(p["detections"] == 2 for p in log)      # the button was seen, and kept as a neighbour
    assert next(m for m in s["mushrooms"] if m["id"] == big)["harvested"], log
    assert s["end_reason"] == "no ready mushroom left: 1 small one left to grow"
    assert any(s["end_reason"] in n for n in notes)
    assert (s["small_total"], s["left_standing"], s["small_disturbed"], s["small_torn_out"]) == (1, 1, 0, 0)
    assert (s["ready_total"], s["ready_harvested"]) == (1, 1)
    dets = json.loads((tmp_path / "summary.json").read_text())
    assert dets["left_standing"] == 1
    assert button not in {p["true_id"] for p in log}
