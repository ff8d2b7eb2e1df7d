"""Stepping and state save/restore cost of the simulation framework (JSON out).

    .venv/bin/python benchmarks/sim_step.py [--out benchmarks/results/sim_step.json]

Measured in one run, so the ratios hold on a shared, noisy machine:
- ``engine_step_us``: a bare ``stepSimulation`` of the one-mushroom-plus-gripper scene (baseline);
- ``bedsim_step_us``: the framework's physics step (engine step + root stress check + detach rule);
- ``control_step_us``: one control period (10 physics steps) plus the grip-force contact readout;
- ``save_us`` / ``restore_us``: in-memory ``BedSim.save`` / ``BedSim.restore`` (with the re-sync of
  attachment and gripper commands); ``save_file_us`` / ``restore_file_us`` via saveBullet files;
- the same for a generated bed of 10 mushrooms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mushroom_harvest.config import Config
from mushroom_harvest.hand import top_down
from mushroom_harvest.mushroom.geometry import margin_height
from mushroom_harvest.scene import Scene, generate_bed, single_mushroom_scene
from mushroom_harvest.sim.world import BedSim


def _time(fn: Callable[[], object], n: int) -> float:
    """Median over 5 batches of the per-call time in microseconds."""
    per = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        per.append((time.perf_counter() - t) / n * 1e6)
    return float(np.median(per))


def _gripped(scene: Scene) -> tuple[BedSim, int]:
    sim = BedSim(scene, Config())
    spec = min(sim.mushrooms, key=lambda m: np.linalg.norm(m.spec.position[:2])).spec
    gripper = sim.add_gripper(top_down(spec.cap_base_centre + spec.axis * margin_height(spec.cap_height) / 2),
                    opening_m=spec.cap_diameter + 0.01)
    gripper.close(2.0)
    sim.settle(0.5)
    if sim.grip_forces(spec.id).sum() < 1.5:
        raise RuntimeError("the gripper did not close on the cap")
    return sim, spec.id


def measure(scene: Scene, label: str) -> dict[str, float]:
    sim, target = _gripped(scene)
    out: dict[str, float] = {"mushrooms": len(scene.mushrooms)}
    out["engine_step_us"] = _time(sim.world.p.stepSimulation, 2000)
    out["bedsim_step_us"] = _time(sim.step_physics, 2000)

    def control() -> None:
        sim.step_control()
        sim.grip_forces(target)

    out["control_step_us"] = _time(control, 200)
    out["physics_steps_per_s"] = 1e6 / out["bedsim_step_us"]
    out["real_time_factor"] = Config().sim.physics_dt_s * out["physics_steps_per_s"]
    out["save_us"] = _time(lambda: sim.discard(sim.save()), 200)  # save (+ freeing it, ~us)
    state = sim.save()
    out["restore_us"] = _time(lambda: sim.restore(state), 2000)
    sim.discard(state)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "s.bullet")
        out["save_file_us"] = _time(lambda: sim.world.save_bullet(path), 100)
        out["restore_file_us"] = _time(lambda: sim.world.restore_bullet(path), 100)
    out["stress_check_overhead"] = out["bedsim_step_us"] / out["engine_step_us"]
    out["target_still_attached"] = float(sim.mushrooms[[m.spec.id for m in sim.mushrooms].index(target)].attached)
    sim.close()
    print(f"{label}: " + ", ".join(f"{k} {v:.3g}" for k, v in out.items()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results/sim_step.json")
    args = ap.parse_args()
    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "one_mushroom_gripper": measure(single_mushroom_scene(), "one mushroom + gripper"),
        "bed_10_gripper": measure(generate_bed(10, seed=0), "bed of 10 + gripper"),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
