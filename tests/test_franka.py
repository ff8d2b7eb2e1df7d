"""The real-robot adapter (robot/franka.py), without a robot and without the Panda library: loading and validating
an exported ``trajectory.json``, the limit check, the 1 kHz controller stream, time scaling, the hand's squeeze
refusal and width mapping, and ``run_on_panda`` (dry run, the missing library, and a fake library's calls)."""

from __future__ import annotations

import copy
import json
import math
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mushroom_harvest.robot.franka import (
    DEFAULT_GRIPPER_SPEED_M_S,
    FrankaLibraryMissingError,
    SqueezeRefusedError,
    check_limits,
    controller_stream,
    divided_differences,
    load_trajectory,
    main,
    run_on_panda,
    scale_speed,
    trajectory_from_dict,
    trajectory_to_dict,
)

DT = 0.001
LIMITS = {"position_lower_rad": [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973],
          "position_upper_rad": [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973],
          "velocity_rad_s": [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61],
          "acceleration_rad_s2": [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0],
          "jerk_rad_s3": [7500.0] * 7}
Q0 = np.array([0.0, -0.8, 0.0, -2.2, 0.0, 1.6, 0.785])
DIRECTION = np.array([1.0, 0.5, 0.8, -0.6, 0.4, 0.7, -0.9])   # per-joint share of the 1-D profile


def _profile(duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Times every DT (the last shorter) and a jerk-limited rest-to-rest profile of unit length: jerk +J for T/4,
    -J for T/2, +J for T/4 (acceleration a triangle up and down, velocity a smooth hump), in closed form as
    q(t) = J sum_i c_i max(t - t_i, 0)^3 / 6 with c = (1, -2, 2) at t_i = (0, T/4, 3T/4). Returns t, s, ds/dt,
    d2s/dt2 and J (peaks: jerk J, acceleration J T/4, velocity J T^2/16; length 2 J (T/4)^3 = 1)."""
    n = math.floor(duration_s / DT + 1e-9)
    t = np.arange(n + 1) * DT
    if duration_s - t[-1] > 1e-9:
        t = np.append(t, duration_s)
    tau = duration_s / 4
    jerk = 1.0 / (2 * tau**3)
    knots, signs = np.array([0.0, tau, 3 * tau]), np.array([1.0, -2.0, 2.0])
    x = np.maximum(t[:, None] - knots[None], 0.0)
    s = jerk * (signs * x**3 / 6).sum(axis=1)
    sd = jerk * (signs * x**2 / 2).sum(axis=1)
    sdd = jerk * (signs * x).sum(axis=1)
    s[-1], sd[-1], sdd[-1] = 1.0, 0.0, 0.0     # the end, exactly (at rest)
    return t, s, sd, sdd, jerk


def _peaks(distance_rad: float, duration_s: float) -> np.ndarray:
    """Per joint: the (velocity, acceleration, jerk) peaks of ``_segment``'s motion, (3, 7)."""
    jerk = abs(distance_rad) / (2 * (duration_s / 4) ** 3) * np.abs(DIRECTION)
    return np.stack([jerk * (duration_s / 4) ** 2, jerk * duration_s / 4, jerk])


def _segment(name: str, q_start: np.ndarray, distance_rad: float, duration_s: float, *, grip_N: Any = None,
             open_to_m: float | None = None, hold_s: float = 0.0) -> dict[str, Any]:
    t, s, sd, sdd, _ = _profile(duration_s)
    d = distance_rad * DIRECTION
    grip = None
    if grip_N is not None:
        grip = [float(g) for g in np.broadcast_to(grip_N(t / duration_s) if callable(grip_N) else grip_N, t.shape)]
    return {"name": name, "t_s": t.tolist(), "q_rad": (q_start + s[:, None] * d).tolist(),
            "qd_rad_s": (sd[:, None] * d).tolist(), "qdd_rad_s2": (sdd[:, None] * d).tolist(), "grip_N": grip,
            "open_to_m": open_to_m, "hold_s": hold_s}


def _plan(approach_s: float = 0.4005, grip_N: float = 2.0) -> list[tuple[str, float, float, dict[str, Any]]]:
    """(name, distance along DIRECTION in rad, duration in s, what the hand does) of each segment."""
    return [("approach", 0.20, approach_s, {"open_to_m": 0.06}),
            ("descent", -0.05, 0.25, {}),
            ("close", 0.0, 0.1, {"grip_N": lambda u: grip_N * u, "hold_s": 0.3}),
            ("uproot", 0.04, 0.3, {"grip_N": grip_N}),
            ("drop", -0.15, 0.35, {"open_to_m": 0.08, "hold_s": 0.5})]


def _document(grip_N: float = 2.0, approach_s: float = 0.4005) -> dict[str, Any]:
    """A small valid pick: approach (opens the hand), descent, close (no motion, squeeze ramp, 0.3 s hold), uproot
    (squeeze held), drop (opens, 0.5 s hold)."""
    segments, q = [], Q0.copy()
    for name, distance, duration, extra in _plan(approach_s, grip_N):
        seg = _segment(name, q, distance, duration, **extra)
        q = np.array(seg["q_rad"][-1])
        segments.append(seg)
    return {"format": 1, "joint_names": [f"panda_joint{i}" for i in range(1, 8)], "sample_dt_s": DT,
            "limits": copy.deepcopy(LIMITS), "gripper": {"max_opening_m": 0.08, "f_safe_N": 3.0},
            "segments": segments,
            "uproot_waypoints": [{"t_s": 0.0, "position_m": [0.5, 0.0, 0.1], "orientation_xyzw": [1.0, 0.0, 0.0, 0.0]},
                                 {"t_s": 0.3, "position_m": [0.5, 0.0, 0.12],
                                  "orientation_xyzw": [1.0, 0.0, 0.0, 0.0]}]}


def _write(tmp_path: Path, doc: dict[str, Any], name: str = "pick_00") -> Path:
    path = tmp_path / name / "trajectory.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def _ticks(doc: dict[str, Any], rate_hz: float = 1000.0) -> int:
    return 1 + sum(math.ceil(s["t_s"][-1] * rate_hz - 1e-6) + round(s["hold_s"] * rate_hz) for s in doc["segments"])


# ------------------------------------------------------------------------------------------------- loading


def test_load_round_trip(tmp_path: Path) -> None:
    doc = _document()
    traj = load_trajectory(_write(tmp_path, doc))
    assert [s.name for s in traj.segments] == ["approach", "descent", "close", "uproot", "drop"]
    assert traj.sample_dt_s == DT and traj.max_opening_m == 0.08 and traj.f_safe_N == 3.0
    for seg, raw in zip(traj.segments, doc["segments"], strict=True):
        assert seg.q_rad.shape == (len(raw["t_s"]), 7)
        np.testing.assert_array_equal(seg.q_rad, np.array(raw["q_rad"]))
        np.testing.assert_array_equal(seg.t_s, np.array(raw["t_s"]))
        assert seg.open_to_m == raw["open_to_m"] and seg.hold_s == raw["hold_s"]
    assert traj.segments[0].grip_N is None and traj.segments[3].grip_N is not None
    assert traj.segments[0].t_s[-1] == pytest.approx(0.4005)   # the last sample is 0.5 ms after the one before
    assert traj.duration_s == pytest.approx(0.4005 + 0.25 + 0.1 + 0.3 + 0.35 + 0.3 + 0.5)
    assert len(traj.uproot_waypoints) == 2 and traj.uproot_waypoints[1].position_m[2] == 0.12
    # and back: the document it came from
    assert json.loads(json.dumps(trajectory_to_dict(traj))) == doc


def _set_format(doc: dict[str, Any]) -> None:
    doc["format"] = 2


def _six_joints(doc: dict[str, Any]) -> None:
    doc["joint_names"] = doc["joint_names"][:6]


def _six_columns(doc: dict[str, Any]) -> None:
    doc["segments"][1]["q_rad"] = [row[:6] for row in doc["segments"][1]["q_rad"]]


def _bad_spacing(doc: dict[str, Any]) -> None:
    doc["segments"][1]["t_s"][5] += 0.0004


def _discontinuity(doc: dict[str, Any]) -> None:
    doc["segments"][2]["q_rad"] = (np.array(doc["segments"][2]["q_rad"]) + np.array([0, 0, 0.01, 0, 0, 0, 0])).tolist()


def _not_at_rest(doc: dict[str, Any]) -> None:
    doc["segments"][3]["qd_rad_s"][-1][1] = 0.1


def _wrong_names(doc: dict[str, Any]) -> None:
    doc["joint_names"][0], doc["joint_names"][1] = doc["joint_names"][1], doc["joint_names"][0]


def _missing_q(doc: dict[str, Any]) -> None:
    del doc["segments"][0]["q_rad"]


def _too_wide(doc: dict[str, Any]) -> None:
    doc["segments"][0]["open_to_m"] = 0.1


@pytest.mark.parametrize(("mutate", "expected"), [
    (_set_format, ["format 2"]),
    (_six_joints, ["joint_names has 6 joints", "7"]),
    (_six_columns, ["segment 1 'descent'", "q_rad has shape", "7)"]),
    (_bad_spacing, ["segment 1 'descent'", "spacing", "t_s[5] - t_s[4] = 0.0014 s"]),
    (_discontinuity, ["segment 2 'close'", "discontinuity", "panda_joint3", "segment 1 'descent'"]),
    (_not_at_rest, ["segment 3 'uproot'", "not end at rest"]),
    (_wrong_names, ["not panda_joint1..panda_joint7 in order"]),
    (_missing_q, ["segment 0 'approach'", "q_rad is missing"]),
    (_too_wide, ["segment 0 'approach'", "open_to_m"]),
])
def test_validation_errors_say_what_is_wrong(tmp_path: Path, mutate, expected: list[str]) -> None:
    doc = _document()
    mutate(doc)
    path = _write(tmp_path, doc)
    with pytest.raises(ValueError) as info:
        load_trajectory(path)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message
    for part in expected:
        assert part in message, message


def test_not_json_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "trajectory.json"
    path.write_text("{format: 1")
    with pytest.raises(ValueError, match=r"trajectory\.json: not JSON"):
        load_trajectory(path)


# ------------------------------------------------------------------------------------------- the limit check


def test_divided_differences_are_exact_for_cubics_on_an_uneven_grid() -> None:
    t = np.array([0.0, 0.001, 0.002, 0.003, 0.0034])
    q = (2.0 + 3.0 * t - 40.0 * t**2 + 1000.0 * t**3)[:, None]
    v, a, j = divided_differences(t, q)
    np.testing.assert_allclose(j[:, 0], 6000.0, rtol=1e-6)
    # for a cubic, 2! f[x0, x1, x2] is q'' at the mean of the three nodes and 1! f[x0, x1] the chord's slope
    np.testing.assert_allclose(a[:, 0], -80.0 + 6000.0 * (t[:-2] + t[1:-1] + t[2:]) / 3, rtol=1e-6)
    np.testing.assert_allclose(v[:, 0], np.diff(q[:, 0]) / np.diff(t), rtol=1e-12)


def test_check_limits_passes_the_good_file(tmp_path: Path) -> None:
    traj = load_trajectory(_write(tmp_path, _document()))
    assert check_limits(traj) == []
    # a tenth of the limits is too little for the approach: reported per joint, with the segment
    tight = check_limits(traj, 0.1)
    assert any("segment 0 'approach', panda_joint1: velocity" in line for line in tight), tight
    assert check_limits(traj, {"velocity": 1.0, "acceleration": 1.0, "jerk": 1.0}) == []


def test_check_limits_flags_a_too_high_jerk(tmp_path: Path) -> None:
    doc = _document()
    seg = doc["segments"][3]                       # uproot: a 100 Hz, 50 urad wiggle on joint 4
    t = np.array(seg["t_s"])
    q = np.array(seg["q_rad"])
    q[:, 3] += 5e-5 * np.sin(2 * np.pi * 100.0 * t) * np.sin(np.pi * t / t[-1]) ** 4
    seg["q_rad"] = q.tolist()
    problems = check_limits(load_trajectory(_write(tmp_path, doc)))
    jerk = [p for p in problems if ": jerk " in p]
    assert jerk and all("segment 3 'uproot', panda_joint4" in p for p in jerk), problems
    assert "exceeds 1 x the limit 7500 rad/s^3" in jerk[0]
    assert not any("'approach'" in p for p in problems)


def test_check_limits_flags_a_too_high_velocity(tmp_path: Path) -> None:
    doc = _document(approach_s=0.1)                # 0.2 rad in 0.1 s: 4 rad/s at the peak on joint 1
    problems = check_limits(load_trajectory(_write(tmp_path, doc)))
    assert any(p.startswith("segment 0 'approach', panda_joint1: velocity 3.99") for p in problems), problems
    assert any("panda_joint1: commanded velocity qd_rad_s" in p for p in problems)


def _at_limits_document() -> dict[str, Any]:
    """``_document`` with its limits set to the motion's own peaks (each reached by some segment), stored to 1e-10
    rad and s as the exporter (motion/export.py) writes them."""
    doc = _document()
    for seg in doc["segments"]:
        for key in ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2"):
            seg[key] = np.round(np.array(seg[key]), 10).tolist()
    peaks = np.max([_peaks(d, T) for _, d, T, _ in _plan()], axis=0)
    for row, key in zip(peaks, ("velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3"), strict=True):
        doc["limits"][key] = row.tolist()
    return doc


def test_check_limits_is_exact_at_the_limits_of_a_rounded_file(tmp_path: Path) -> None:
    """A motion exactly at its limits, stored as the exporter does, passes; slightly lower limits do not (the
    margins are for rounding only: for the jerk up to 8e-10 / dt^3 = 0.8 rad/s^3, 0.7 % of this slow drop's)."""
    doc = _at_limits_document()
    assert check_limits(load_trajectory(_write(tmp_path, doc))) == []
    tighter = check_limits(load_trajectory(_write(tmp_path, doc)), {"velocity": 0.999, "jerk": 0.99})
    assert any(": velocity " in p for p in tighter) and any(": jerk " in p for p in tighter), tighter
    assert all("'drop'" in p for p in tighter if ": jerk " in p)     # the drop has the highest jerk


def test_check_limits_flags_a_position_and_an_inconsistent_qd(tmp_path: Path) -> None:
    doc = _document()
    doc["limits"]["position_upper_rad"][0] = 0.1   # the approach goes to 0.2 rad on joint 1
    doc["segments"][1]["qd_rad_s"][100][4] += 0.2  # descent: a qd that the positions do not show
    problems = check_limits(load_trajectory(_write(tmp_path, doc)))
    assert any("segment 0 'approach', panda_joint1: position 0.2000 rad" in p and "upper limit" in p for p in problems)
    assert any("segment 1 'descent', panda_joint5: qd_rad_s differs" in p for p in problems), problems


# -------------------------------------------------------------------------------------- the controller stream


def test_controller_stream_ticks_samples_and_hand(tmp_path: Path) -> None:
    doc = _document()
    traj = load_trajectory(_write(tmp_path, doc))
    stream = controller_stream(traj, squeeze="width", contact_width_m=0.035)
    assert len(stream) == _ticks(doc)
    assert abs(len(stream) - 1 - traj.duration_s * 1000) <= len(doc["segments"])   # the short last samples
    # each segment's samples, in order, from the tick of its first sample; each hold repeats the last one at rest
    for k, seg in enumerate(traj.segments):
        start = stream.segment_start_tick[k]
        n = len(seg.t_s)
        np.testing.assert_array_equal(stream.q_rad[start:start + n], seg.q_rad)
        np.testing.assert_array_equal(stream.qd_rad_s[start + 1:start + n], seg.qd_rad_s[1:])
        n_hold = round(seg.hold_s * 1000)
        held = stream.q_rad[start + n:start + n + n_hold]
        assert len(held) == n_hold and np.all(held == seg.q_rad[-1])
        assert np.all(stream.qd_rad_s[start + n:start + n + n_hold] == 0.0)
    np.testing.assert_array_equal(stream.q_rad[-1], traj.segments[-1].q_rad[-1])
    assert stream.segment_start_tick[:3] == (0, 401, 651)
    # the hand: open at the start, close (mapped to a width) where 'close' starts, not again for 'uproot', open to drop
    cmds = [(c.tick, c.segment, c.action, c.width_m) for c in stream.gripper_commands]
    close_tick, drop_tick = stream.segment_start_tick[2], stream.segment_start_tick[4]
    assert cmds == [(0, "approach", "move", 0.06), (close_tick, "close", "move", 0.035),
                    (drop_tick, "drop", "move", 0.08)]
    assert stream.gripper_commands[1].squeeze_N == pytest.approx(2.0)
    assert any("not enforced by the hand" in note for note in stream.notes)
    # iterating gives the same ticks, the commands on theirs
    rows = list(stream)
    assert len(rows) == len(stream)
    assert [i for i, row in enumerate(rows) if row[3] is not None] == [0, close_tick, drop_tick]
    assert rows[close_tick][3][0].segment == "close" and rows[5][0] == pytest.approx(0.005)


def test_a_squeeze_below_what_the_hand_can_do_is_refused(tmp_path: Path) -> None:
    traj = load_trajectory(_write(tmp_path, _document(grip_N=2.0)))
    with pytest.raises(SqueezeRefusedError) as info:
        controller_stream(traj)
    message = str(info.value)
    assert "\n" not in message and "segment 2 'close'" in message and "2 N" in message and "30 N" in message
    assert "squeeze='width'" in message and "not enforced by the hand" in message
    with pytest.raises(ValueError, match="needs contact_width_m"):
        controller_stream(traj, squeeze="width")
    with pytest.raises(ValueError, match=r"wider than the 0\.06 m the hand was opened to"):
        controller_stream(traj, squeeze="width", contact_width_m=0.07)


def test_a_squeeze_the_hand_can_do_is_a_grasp(tmp_path: Path) -> None:
    traj = load_trajectory(_write(tmp_path, _document(grip_N=40.0)))
    stream = controller_stream(traj)
    grasps = [c for c in stream.gripper_commands if c.action == "grasp"]
    assert len(grasps) == 1 and grasps[0].force_N == pytest.approx(40.0)
    assert grasps[0].tick == stream.segment_start_tick[2] and grasps[0].epsilon_outer_m == 0.06
    with pytest.raises(SqueezeRefusedError, match="above the Franka Hand's continuous 70 N"):
        controller_stream(load_trajectory(_write(tmp_path, _document(grip_N=80.0), "pick_01")))


def test_the_hand_closes_at_the_speed_the_file_was_planned_for(tmp_path: Path) -> None:
    """``gripper.grasp_speed_m_s`` (what ``harvest.grasp_speed_m_s`` timed the close's hold for) sets
    the hand's speed; an explicit speed overrides it; a file without it gets the default, and a
    non-positive one is refused at load."""
    doc = _document(grip_N=40.0)
    plain = controller_stream(load_trajectory(_write(tmp_path, doc)))
    doc["gripper"]["grasp_speed_m_s"] = 0.01
    traj = load_trajectory(_write(tmp_path, doc, "pick_01"))
    assert traj.grasp_speed_m_s == 0.01
    assert trajectory_to_dict(traj)["gripper"]["grasp_speed_m_s"] == 0.01
    assert {c.speed_m_s for c in plain.gripper_commands} == {DEFAULT_GRIPPER_SPEED_M_S}
    assert {c.speed_m_s for c in controller_stream(traj).gripper_commands} == {0.01}
    assert {c.speed_m_s for c in controller_stream(traj, gripper_speed_m_s=0.03).gripper_commands} == {0.03}
    doc["gripper"]["grasp_speed_m_s"] = 0.0
    with pytest.raises(ValueError, match=r"gripper\.grasp_speed_m_s 0\.0 is not positive"):
        load_trajectory(_write(tmp_path, doc, "pick_02"))


def test_controller_stream_at_another_rate(tmp_path: Path) -> None:
    doc = _document()
    traj = load_trajectory(_write(tmp_path, doc))
    stream = controller_stream(traj, rate_hz=500.0, squeeze="width", contact_width_m=0.035)
    assert len(stream) == _ticks(doc, 500.0)
    np.testing.assert_allclose(stream.q_rad[-1], traj.segments[-1].q_rad[-1], atol=1e-12)
    assert np.abs(np.diff(stream.q_rad, axis=0) * 500.0).max() < 2.175


# ------------------------------------------------------------------------------------------------ speed scale


def test_half_speed_doubles_the_duration_and_halves_the_peak_velocity(tmp_path: Path) -> None:
    doc = _document()
    traj = load_trajectory(_write(tmp_path, doc))
    slow = scale_speed(traj, 0.5)
    assert slow.motion_s == pytest.approx(2 * traj.motion_s, abs=1e-9) and slow.hold_s == traj.hold_s
    for fast, half in zip(traj.segments, slow.segments, strict=True):
        assert half.t_s[-1] == pytest.approx(2 * fast.t_s[-1], abs=1e-9)
        np.testing.assert_allclose(half.q_rad[[0, -1]], fast.q_rad[[0, -1]], atol=1e-12)
        if fast.q_rad[-1, 0] != fast.q_rad[0, 0]:
            v_fast = np.abs(divided_differences(fast.t_s, fast.q_rad)[0]).max()
            v_half = np.abs(divided_differences(half.t_s, half.q_rad)[0]).max()
            assert v_half == pytest.approx(0.5 * v_fast, rel=2e-3)
            assert np.abs(half.qd_rad_s).max() == pytest.approx(0.5 * np.abs(fast.qd_rad_s).max(), rel=2e-3)
            a_fast = np.abs(divided_differences(fast.t_s, fast.q_rad)[1]).max()
            a_half = np.abs(divided_differences(half.t_s, half.q_rad)[1]).max()
            assert a_half == pytest.approx(0.25 * a_fast, rel=1e-2)
    assert slow.uproot_waypoints[1].t_s == pytest.approx(0.6)
    assert check_limits(slow) == []
    # still a valid file
    again = load_trajectory(_write(tmp_path, trajectory_to_dict(slow), "slow"))
    assert again.motion_s == pytest.approx(slow.motion_s)
    # and the stream is twice as long in motion
    stream = controller_stream(slow, squeeze="width", contact_width_m=0.035)
    assert stream.duration_s == pytest.approx(2 * traj.motion_s + traj.hold_s, abs=0.006)
    assert scale_speed(traj, 1.0) is traj
    for s in (0.3, 0.7, 0.999998):                # 0.999998: the descent ends 0.5 us after a grid point
        trajectory_from_dict(trajectory_to_dict(scale_speed(traj, s)))
    for bad in (0.0, 1.5, -1.0):
        with pytest.raises(ValueError, match="speed_scale must be in"):
            scale_speed(traj, bad)


def test_scaling_a_file_at_its_limits_scales_them(tmp_path: Path) -> None:
    """At s, velocity, acceleration and jerk peak at s, s^2 and s^3 times the limits they were at; the interpolant's
    jerk may exceed s^3 by a few per cent where the profile's jerk switches sign within a sample interval."""
    traj = load_trajectory(_write(tmp_path, _at_limits_document()))
    for s in (0.9, 0.5):
        scaled = scale_speed(traj, s)
        assert check_limits(scaled, {"velocity": s, "acceleration": s**2, "jerk": 1.05 * s**3}) == []
        assert check_limits(scaled, {"velocity": 0.999 * s, "jerk": 1.0}) != []     # and no slower than that


# ----------------------------------------------------------------------------------------------- run_on_panda


def test_dry_run_works_without_the_library(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "panda_py", None)      # an import of panda_py now fails
    path = _write(tmp_path, _document())
    lines: list[str] = []
    plan = run_on_panda(path, "172.16.0.2", speed_scale=0.5, dry_run=True, squeeze="width", contact_width_m=0.035,
                        echo=lines.append)
    assert plan.dry_run and not plan.executed
    assert plan.scaled_motion_s == pytest.approx(2 * plan.motion_s, abs=1e-9)
    assert plan.stream.duration_s == pytest.approx(plan.scaled_motion_s + plan.hold_s, abs=0.006)
    np.testing.assert_array_equal(plan.start_q_rad, Q0)
    text = "\n".join(lines)
    assert "172.16.0.2 (dry run: nothing is sent)" in text and "speed_scale 0.5" in text
    assert "move_to_joint_position" in text and "segment 4 'drop'" in text and "move to 0.0350 m" in text
    # the refusal happens in a dry run too
    with pytest.raises(SqueezeRefusedError):
        run_on_panda(path, "172.16.0.2", dry_run=True, echo=None)


def test_run_without_the_library_says_how_to_install_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "panda_py", None)
    path = _write(tmp_path, _document(grip_N=40.0))
    with pytest.raises(FrankaLibraryMissingError) as info:
        run_on_panda(path, "172.16.0.2", echo=None)
    assert "pip install panda-python" in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, ImportError)


def test_run_refuses_a_file_over_its_limits(tmp_path: Path) -> None:
    path = _write(tmp_path, _document(approach_s=0.1))
    with pytest.raises(ValueError, match="breaks its limits, not sent: segment 0 'approach'"):
        run_on_panda(path, "172.16.0.2", dry_run=True, echo=None)


class _FakeRobot:
    """Stands in for panda_py: records the calls, in order, and the number of ticks sent at each hand command."""

    def __init__(self, grasp_ok: bool = True) -> None:
        self.events: list[tuple[Any, ...]] = []
        self.ticks = 0
        self.q = np.zeros(7)
        self.grasp_ok = grasp_ok
        fake = self

        class Context:
            def __init__(self, frequency: float, max_iter: int) -> None:
                self.left = max_iter
                fake.events.append(("context", frequency, max_iter))

            def __enter__(self) -> Context:
                return self

            def __exit__(self, *exc: object) -> bool:
                return False

            def ok(self) -> bool:
                self.left -= 1
                return self.left >= 0

        class Panda:
            def __init__(self, hostname: str) -> None:
                fake.events.append(("connect", hostname))

            @property
            def q(self) -> np.ndarray:
                return fake.q

            def move_to_joint_position(self, q: np.ndarray, speed_factor: float) -> bool:
                fake.events.append(("move_to", np.array(q), speed_factor))
                fake.q = np.array(q)
                return True

            def start_controller(self, controller: object) -> None:
                fake.events.append(("start",))

            def stop_controller(self) -> None:
                fake.events.append(("stop",))

            def create_context(self, frequency: float, max_runtime: float = 0.0, max_iter: int = 0) -> Context:
                return Context(frequency, max_iter)

        class JointPosition:
            def set_control(self, q: np.ndarray, dq: np.ndarray) -> None:
                fake.ticks += 1
                fake.q = np.array(q)

        class Gripper:
            def __init__(self, hostname: str) -> None:
                fake.events.append(("gripper", hostname))

            def read_once(self) -> types.SimpleNamespace:
                return types.SimpleNamespace(max_width=0.0801)

            def move(self, width: float, speed: float) -> bool:
                fake.events.append(("hand move", fake.ticks, width))
                return True

            def grasp(self, width: float, speed: float, force: float, epsilon_inner: float,
                      epsilon_outer: float) -> bool:
                fake.events.append(("hand grasp", fake.ticks, force))
                return fake.grasp_ok

        self.panda_py = types.ModuleType("panda_py")
        self.panda_py.Panda = Panda
        self.controllers = types.ModuleType("panda_py.controllers")
        self.controllers.JointPosition = JointPosition
        self.libfranka = types.ModuleType("panda_py.libfranka")
        self.libfranka.Gripper = Gripper

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        for name, module in (("panda_py", self.panda_py), ("panda_py.controllers", self.controllers),
                             ("panda_py.libfranka", self.libfranka)):
            monkeypatch.setitem(sys.modules, name, module)


def test_run_sends_the_stream_and_the_hand_commands_in_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeRobot()
    fake.install(monkeypatch)
    plan = run_on_panda(_write(tmp_path, _document(grip_N=40.0)), "10.0.0.2", speed_scale=0.5, echo=None)
    stream = plan.stream
    assert plan.executed and fake.ticks == len(stream)
    kinds = [e[0] for e in fake.events]
    assert kinds[:4] == ["connect", "gripper", "move_to", "start"] and kinds[-1] == "stop"
    np.testing.assert_array_equal(fake.events[2][1], stream.q_rad[0])
    assert fake.events[2][2] == 0.1
    hand = [e for e in fake.events if e[0].startswith("hand")]
    close, drop = stream.segment_start_tick[2], stream.segment_start_tick[4]
    # each after its tick was sent (ticks counted from 1)
    assert hand == [("hand move", 1, 0.06), ("hand grasp", close + 1, 40.0), ("hand move", drop + 1, 0.08)]
    assert all(e[1] == 1000.0 for e in fake.events if e[0] == "context")
    np.testing.assert_array_equal(fake.q, stream.q_rad[-1])


def test_a_failed_grasp_stops_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeRobot(grasp_ok=False)
    fake.install(monkeypatch)
    with pytest.raises(RuntimeError, match="the hand's grasp failed"):
        run_on_panda(_write(tmp_path, _document(grip_N=40.0)), "10.0.0.2", echo=None)
    assert fake.events[-1] == ("stop",)
    stream = controller_stream(load_trajectory(tmp_path / "pick_00" / "trajectory.json"))
    assert fake.ticks == stream.segment_start_tick[2] + 1      # nothing sent after the failed grasp


def test_command_line_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _write(tmp_path, _document())
    bad = _write(tmp_path, _document(approach_s=0.1), "pick_01")
    assert main(["check", str(good)]) == 0
    assert main(["check", str(good), str(bad)]) == 1
    out = capsys.readouterr().out
    assert f"{good}: OK" in out and f"{bad}: " in out and "velocity 3.99" in out
