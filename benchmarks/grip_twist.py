"""How much of a turn of the hand a rooted cap held in the fingers follows, per engine (hold and twist).

The contact traces of lost raised grips on rough beds (docs/beds.md) show the real world's cap
turning some 10 deg in the fingers during the planned bend. Whether the planner's master can
foresee that depends on how its fingers resist a turn. This puts the default mushroom, rooted,
in each engine's master, closes the fingers on it with the given squeeze, then turns the hand
about the world x axis through the TCP (across the fingers' closing axis) at 0.3 rad/s with
the squeeze held, for 40 control periods, and records the hand's turn, the cap's tilt and whether
the root failed. A cap that turns with the hand has tilt = turn; one that stays has tilt 0 while
the hand turns about it. Then, in PyBullet, a torque about x on the rooted cap with the hand
still, held at 3 N or with the hand open (the root alone): how far the fingers let it tilt.
MuJoCo runs at its default ``mujoco.hold_impedance`` (MuJoCo's own, whose soft hold on the
root's base, weld and rack lets the cap follow the hand) and at each ``--impedance`` (0.999:
rigid, as PyBullet's), and MuJoCo's rollout cost at each (wall time, the cases interleaved).
The rest is simulated time only: the machine's load does not change those numbers.

    .venv/bin/python benchmarks/grip_twist.py [--impedance 0.999] [--out benchmarks/results/grip_twist.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import Config
from mushroom_harvest.planning.planner import ENGINES, make_master
from mushroom_harvest.scene import single_mushroom_scene
from mushroom_harvest.task import HAND_QUAT, Q

TURN_RAD_S = 0.3
PERIODS = 40


def twist(engine: str, friction: float, grip_N: float, impedance: float | None = None) -> dict[str, object]:
    """One hold-and-twist in ``engine``'s master; every 8th period's hand turn and cap tilt (deg).
    ``impedance``: MuJoCo's ``mujoco.hold_impedance`` (None: the default, MuJoCo's own)."""
    cfg = Config().replace(mushroom={"cap_lateral_friction": friction})
    if impedance is not None:
        cfg = cfg.replace(mujoco={"hold_impedance": impedance})
    u = make_master(engine, single_mushroom_scene(), 0, cfg, 1)
    try:
        u.close_on_cap(grip_N)
        r0 = Rotation.from_quat(u.quantities()[HAND_QUAT])
        action = np.r_[0.0, 0.0, 0.0, TURN_RAD_S, 0.0, 0.0, grip_N / cfg.gripper.f_safe_N]
        rows = np.array([u.apply(action) for _ in range(PERIODS)])
        give = _mujoco_give_mm(u) if engine == "mujoco" else {}
    finally:
        u.close()
    hand = np.degrees([(Rotation.from_quat(q) * r0.inv()).magnitude() for q in rows[:, HAND_QUAT]])
    tilt = rows[:, Q["tilt_deg"]]
    keep = slice(7, None, 8)
    return {"engine": engine, "cap_friction": friction, "grip_N": grip_N,
            "hold_impedance": cfg.mujoco.hold_impedance if engine == "mujoco" else None,
            "t_s": [round(float(t), 3) for t in (np.arange(PERIODS) + 1)[keep] * cfg.sim.control_dt_s],
            "hand_turn_deg": [round(float(v), 2) for v in hand[keep]],
            "cap_tilt_deg": [round(float(v), 2) for v in tilt[keep]],
            "cap_share_of_turn": round(float(tilt[-1] / hand[-1]), 3),
            "root_failed": bool(rows[-1, Q["attached"]] < 0.5), **give}


def _mujoco_give_mm(u: object) -> dict[str, float]:
    """MuJoCo only: how far the held root's base has slid sideways on its (held) slides and how
    far the coupled fingers' midpoint has moved from the hand's centre (half their difference),
    mm: what the equalities gave."""
    from mushroom_harvest.mjsim.uproot import _QPOS

    state = u.physics                                   # type: ignore[attr-defined]
    base = state[u._base[u.index][:2]]                  # type: ignore[attr-defined]
    left, right = (state[i + _QPOS] for i in u.master_model.finger_qpos)   # type: ignore[attr-defined]
    return {"root_base_slide_mm": round(float(np.linalg.norm(base)) * 1e3, 2),
            "finger_midpoint_shift_mm": round(abs(float(left - right)) / 2.0 * 1e3, 2)}


def step_cost(impedances: list[float], samples: int = 12, horizon: int = 20, repeats: int = 15) -> dict[str, object]:
    """MuJoCo's rollout cost per control step at each ``mujoco.hold_impedance``, measured as
    ``benchmarks/planner.py`` measures it (``step_cost_us``: one thread, the fingers on the default
    cap, the hand still), the cases interleaved so that a shared machine's load falls on each
    alike; the best of ``repeats`` each, and each against the first."""
    from planner import step_cost_us  # benchmarks/planner.py, beside this script

    best = {imp: np.inf for imp in impedances}
    for _ in range(repeats):
        for imp in impedances:
            cfg = Config().replace(mushroom={"cap_lateral_friction": 0.3}, mujoco={"hold_impedance": imp})
            us = step_cost_us("mujoco", cfg, samples, horizon, repeats=1)["us_per_control_step"]
            best[imp] = min(best[imp], us)
    return {"samples": samples, "horizon": horizon,
            "rows": [{"hold_impedance": imp, "us_per_control_step": round(best[imp], 1),
                      "vs_first": round(best[imp] / best[impedances[0]], 3)} for imp in impedances]}


def held_torque(torque_Nm: float, grip_N: float | None) -> dict[str, object]:
    """PyBullet only: a torque about world x on the rooted cap for 0.5 s, held in the fingers at
    ``grip_N`` (None: the hand open, the root alone), the hand still; the cap's tilt (deg)."""
    import pybullet

    from mushroom_harvest.sim.mushroom import CAP_LINK

    cfg = Config().replace(mushroom={"cap_lateral_friction": 1.0})
    u = make_master("pybullet", single_mushroom_scene(), 0, cfg, 1)
    try:
        if grip_N is None:
            u.gripper.open(cfg.gripper.max_opening_m)
            u.sim.settle(0.3)
        else:
            u.close_on_cap(grip_N)
        p, cap = u.sim.world.p, u.mushroom.body.uid
        tilt0 = u.mushroom.axis_state()[2]
        for _ in range(round(0.5 / cfg.sim.physics_dt_s)):
            p.applyExternalTorque(cap, CAP_LINK, [torque_Nm, 0.0, 0.0], pybullet.WORLD_FRAME)
            u.sim.step_physics()
        return {"torque_Nm": torque_Nm, "grip_N": grip_N,
                "tilt_change_deg": round(float(u.mushroom.axis_state()[2] - tilt0), 3)}
    finally:
        u.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results/grip_twist.json")
    ap.add_argument("--impedance", type=float, nargs="*", default=[0.999],
                    help="MuJoCo's mujoco.hold_impedance values to run beside the default (MuJoCo's own)")
    args = ap.parse_args()
    cases = [(e, imp) for e in ENGINES for imp in ((None,) if e != "mujoco" else (None, *args.impedance))]
    rows = [twist(e, mu, f, imp) for e, imp in cases for mu in (0.3, 1.0) for f in (2.0, 3.0)]
    for r in rows:
        imp = "" if r["hold_impedance"] is None else f" (impedance {r['hold_impedance'] or 'default'})"
        print(f"{r['engine']:9s}{imp} mu {r['cap_friction']:.1f} grip {r['grip_N']:.1f} N: "
              f"hand {r['hand_turn_deg'][-1]:5.2f} deg, cap {r['cap_tilt_deg'][-1]:5.2f} deg "
              f"({r['cap_share_of_turn']:.0%}), root failed: {r['root_failed']}"
              + (f"; root base slid {r['root_base_slide_mm']:.2f} mm, fingers' midpoint moved "
                 f"{r['finger_midpoint_shift_mm']:.2f} mm" if "root_base_slide_mm" in r else ""))
    cost = step_cost([Config().mujoco.hold_impedance, *args.impedance])
    for r in cost["rows"]:
        print(f"mujoco    (impedance {r['hold_impedance'] or 'default'}) rollouts: {r['us_per_control_step']:.0f} us "
              f"per control step, {r['vs_first']:.2f}x the default's")
    held = [held_torque(t, g) for g in (None, 3.0) for t in (0.0, 0.0005, 0.001, 0.002)]
    for r in held:
        how = "open hand" if r["grip_N"] is None else "held at 3 N"
        print(f"pybullet  torque {r['torque_Nm'] * 1e3:.1f} mN m, {how}: tilt {r['tilt_change_deg']:+.3f} deg")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"turn_rad_s": TURN_RAD_S, "periods": PERIODS, "rows": rows, "mujoco_step_cost": cost,
           "held_torque_pybullet": held}
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
