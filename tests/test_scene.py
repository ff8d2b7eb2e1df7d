"""The bed format and the bed generator."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mushroom_harvest.config import ConfigError
from mushroom_harvest.scene import generate_bed, load_scene, scene_from_dict

EXAMPLE = {
    "bed": {"size": [0.30, 0.30], "casing_height": 0.0},
    "mushrooms": [{"id": 0, "position": [0.02, -0.01, 0.0], "orientation": [0, 0, 0, 1],
                   "cap_diameter": 0.045, "cap_height": 0.020, "stem_diameter": 0.015,
                   "stem_height": 0.030}],
}


def test_example_loads_and_apex_follows_the_contract(tmp_path: Path) -> None:
    path = tmp_path / "bed.yaml"
    path.write_text(yaml.safe_dump(EXAMPLE))
    scene = load_scene(path)
    m = scene.mushrooms[0]
    np.testing.assert_allclose(m.apex, [0.02, -0.01, 0.05])
    # a tilted mushroom: the apex moves along the tilted axis
    s = math.sin(math.radians(10) / 2)
    tilted = dict(EXAMPLE["mushrooms"][0], orientation=[s, 0.0, 0.0, math.cos(math.radians(10) / 2)])
    m2 = scene_from_dict({"mushrooms": [tilted]}).mushrooms[0]
    axis = np.array([0.0, -math.sin(math.radians(10)), math.cos(math.radians(10))])
    np.testing.assert_allclose(m2.apex, np.array([0.02, -0.01, 0.0]) + 0.05 * axis, atol=1e-12)
    assert m2.tilt_deg == pytest.approx(10.0)


def test_json_and_yaml_round_trip(tmp_path: Path) -> None:
    """Bit for bit: a resume replays a generated bed's picks into the bed loaded from its file and
    refuses where a mushroom ends 1 um away; a quaternion renormalised on load (the last digit of
    one in the rough bed 6000) grew to 65 mm over five replayed picks."""
    for scene in (generate_bed(6, seed=1), generate_bed(6, seed=6000, casing="rough", pins=8)):
        for name in ("b.yaml", "b.json"):
            scene.save(tmp_path / name)
            back = load_scene(tmp_path / name)
            assert [m.to_dict() for m in back.mushrooms] == [m.to_dict() for m in scene.mushrooms]
            assert [m.orientation for m in back.mushrooms] == [m.orientation for m in scene.mushrooms]
    data = {"mushrooms": [dict(EXAMPLE["mushrooms"][0], orientation=[0, 0, 0, 2])]}
    assert scene_from_dict(data).mushrooms[0].orientation == (0.0, 0.0, 0.0, 1.0)   # still normalised


def _bad(**changes: object) -> dict:
    m = dict(EXAMPLE["mushrooms"][0])
    m.update(changes)
    return {"mushrooms": [m]}


@pytest.mark.parametrize(("data", "needle"), [
    (_bad(cap_diameter=-0.04), "cap_diameter = -0.04"),
    (_bad(stem_height=0.0), "stem_height = 0.0"),
    (_bad(position=[0, 0]), "position"),
    (_bad(orientation=[0, 0, 0, 0]), "quaternion must not be zero"),
    (_bad(stem_diameter=0.05), "stem_diameter = 0.05: must be < cap_diameter"),
    (_bad(cap_height=0.04), "cap_height = 0.04"),
    (_bad(yield_stress_Pa=-3), "yield_stress_Pa = -3"),
    (_bad(colour="brown"), "unknown key"),
    ({"mushrooms": [EXAMPLE["mushrooms"][0], EXAMPLE["mushrooms"][0]]}, "duplicate id"),
    ({"bed": {"size": [0.3, -1]}, "mushrooms": []}, "bed.size"),
])
def test_malformed_beds_give_one_clear_line(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        scene_from_dict(data, where="bed.yaml")
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_cli_malformed_bed_exit_code(tmp_path: Path) -> None:
    path = tmp_path / "bed.yaml"
    path.write_text(yaml.safe_dump(_bad(cap_diameter="big")))
    out = subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", "scene", "check", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "cap_diameter" in out.stderr


def test_generator_is_seeded_and_realistic() -> None:
    a, b, c = generate_bed(10, seed=3), generate_bed(10, seed=3), generate_bed(10, seed=4)
    assert a == b and a != c
    beds = [generate_bed(12, seed=s) for s in range(8)]
    touching = 0
    for bed in beds:
        for m in bed.mushrooms:
            assert 0.035 <= m.cap_diameter <= 0.055
            assert 0.010 <= m.stem_diameter <= 0.020 + 1e-9
            assert 0.025 <= m.stem_height <= 0.045
            assert m.tilt_deg <= 8.0 + 1e-6
            assert abs(m.position[0]) < 0.15 and abs(m.position[1]) < 0.15
        caps = [(m.cap_base_centre[:2], m.cap_diameter / 2) for m in bed.mushrooms]
        for i in range(len(caps)):
            for j in range(i + 1, len(caps)):
                gap = np.linalg.norm(caps[i][0] - caps[j][0]) - caps[i][1] - caps[j][1]
                assert gap > 0.0
                touching += gap < 0.002
    assert touching >= 8, "the generator should make clusters of touching caps"


def test_generated_beds_do_not_interpenetrate_in_the_engine() -> None:
    from mushroom_harvest.sim.world import BedSim

    for seed in range(3):
        with BedSim(generate_bed(12, seed=seed)) as sim:
            for i, a in enumerate(sim.mushrooms):
                for b in sim.mushrooms[i + 1:]:
                    pts = sim.world.closest_points(a.body, b.body, 0.0005)
                    assert all(p[8] > -1e-4 for p in pts), f"seed {seed}: {a.spec.id} and {b.spec.id} overlap"


def test_generator_says_when_the_bed_is_too_small() -> None:
    with pytest.raises(ConfigError, match="cannot fit"):
        generate_bed(60, seed=0, size=(0.1, 0.1))
