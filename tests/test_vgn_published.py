"""VGN's published network (ethz-asl/vgn ``vgn_conv.pth``) in this project: its weights' layout,
its grasp conventions, and ``grasp-eval``.

The tests that need the published weights read their path from ``MUSHROOM_VGN_WEIGHTS`` and skip
without it (the weights are third-party and never part of the project; docs/grasping.md says
where VGN publishes them)."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from click.testing import CliRunner

from mushroom_harvest.config import Config, ConfigError
from mushroom_harvest.grasping import make_detector, select_target
from mushroom_harvest.grasping.commands import grasp_cmd, grasp_eval_cmd
from mushroom_harvest.grasping.network import (
    LAYOUT_PROJECT,
    LAYOUT_VGN,
    VGN_KEY_MAP,
    NetConfig,
    VgnNet,
    from_vgn_layout,
    load_weights,
    to_vgn_layout,
)
from mushroom_harvest.grasping.vgn import PROJECT_CONVENTION, VGN_CONVENTION, VgnDetector, VgnSettings
from mushroom_harvest.hand import FINGER_JOINT_Z_M, TCP_OFFSET_M
from mushroom_harvest.perception.fusion import Fusion, VgnGrid
from mushroom_harvest.scene import Bed, Scene, default_mushroom, generate_bed
from mushroom_harvest.task import grip_point

WEIGHTS = os.environ.get("MUSHROOM_VGN_WEIGHTS", "")
needs_weights = pytest.mark.skipif(
    not WEIGHTS or not Path(WEIGHTS).is_file(),
    reason="VGN's published weights not given: set MUSHROOM_VGN_WEIGHTS to ethz-asl/vgn's vgn_conv.pth "
           "(docs/grasping.md)")

TCP_TOLERANCE_M = 0.010   # the published VGN's TCP to the cap's true grip point (its voxel is 7.5 mm)


# ----------------------------------------------------------------------------- the weights' layout


def test_vgn_layout_round_trips_through_the_key_map(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = VgnNet().eval()
    state = to_vgn_layout(net.state_dict())
    assert {k.rpartition(".")[0] for k in state} == set(VGN_KEY_MAP)      # VGN's module names only
    assert from_vgn_layout(state).keys() == net.state_dict().keys()
    path = tmp_path / "vgn_conv.pth"
    torch.save(state, path)                                              # a bare state dict, as VGN saves
    loaded, record, layout = load_weights(path)
    assert layout == LAYOUT_VGN and record["parameters"] == 313_238
    x = torch.rand(1, 1, 40, 40, 40)
    for a, b in zip(net(x), loaded(x), strict=True):
        assert torch.equal(a, b)
    # a bare state dict in this project's layout loads too, and says so
    own = tmp_path / "own.pth"
    torch.save(net.state_dict(), own)
    assert load_weights(own)[2] == LAYOUT_PROJECT
    # and the detector made from VGN's layout takes VGN's conventions and post-processing
    det = VgnDetector.from_checkpoint(path)
    assert det.convention == VGN_CONVENTION and det.settings == VgnSettings.vgn()


def test_bad_weight_files_are_one_line_errors(tmp_path: Path) -> None:
    state = to_vgn_layout(VgnNet(NetConfig.scaled(0.25)).state_dict())
    renamed = {k.replace("encoder.conv1", "encoder.first"): v for k, v in state.items()}
    torch.save(renamed, wrong := tmp_path / "wrong.pth")
    torch.save(torch.zeros(3), tensor := tmp_path / "tensor.pth")
    torch.save([1, 2], listed := tmp_path / "list.pth")
    (junk := tmp_path / "junk.pth").write_text("not a torch file")
    full = to_vgn_layout(VgnNet().state_dict())
    full["conv_qual.weight"] = torch.zeros(1, 16, 3, 3, 3)                # the right names, a wrong shape
    torch.save(full, shape := tmp_path / "shape.pth")
    for bad, words in ((wrong, "match neither"), (tensor, "not a state dict"), (listed, "not a state dict"),
                       (junk, "not a readable"), (shape, "do not match"), (tmp_path / "missing.pth", "no such")):
        with pytest.raises(ConfigError) as exc:
            load_weights(bad)
        assert words in str(exc.value) and "\n" not in str(exc.value), (bad, str(exc.value))


def test_weights_are_for_the_vgn_detector_only(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="only the vgn detector"):
        make_detector("analytic", weights=tmp_path / "w.pth")
    with pytest.raises(ConfigError, match="both given"):
        make_detector("vgn", tmp_path / "a.pt", weights=tmp_path / "b.pth")


# ----------------------------------------------------------------------------- VGN's grasp conventions


class _Peak(VgnNet):
    """Quality one peak at voxel (20, 21, 9); orientation a top-down grasp (approach world -z)."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = torch.full((1, 40, 40, 40), 0.01)
        q[0, 20, 21, 9] = 1.0
        r = torch.zeros((1, 4, 40, 40, 40))
        r[:, 0] = 1.0                         # 180 deg about x: the hand's +z along world -z
        return q, r, torch.full((1, 40, 40, 40), 4.0)


def test_vgn_grasp_is_at_the_voxel_corner_and_its_tcp_moves_to_the_pads() -> None:
    grid = np.zeros((40, 40, 40), dtype=np.float32)
    grid[:, :, :8] = 0.2
    grid[:, :, 8:12] = 0.8
    origin = np.array([-0.15, -0.15, -0.05])
    fusion = Fusion(np.zeros((0, 3)), np.zeros((0, 3)), VgnGrid(grid, origin, 0.0075))
    cfg = Config()
    settings = VgnSettings.vgn(sigma_vox=0.0, threshold=0.5)
    vgn = VgnDetector(_Peak(NetConfig.scaled(0.1)), cfg, settings, convention=VGN_CONVENTION).detect(fusion, [])
    own = VgnDetector(_Peak(NetConfig.scaled(0.1)), cfg, settings, convention=PROJECT_CONVENTION).detect(fusion, [])
    assert len(vgn) == len(own) == 1
    corner = origin + np.array([20, 21, 9]) * 0.0075
    tips_past_tcp = FINGER_JOINT_Z_M + cfg.gripper.finger_length_m - TCP_OFFSET_M
    # VGN's TCP is 5 cm behind the finger tips, this project's 9 mm: 41 mm further along the approach
    np.testing.assert_allclose(vgn[0].position, corner + np.array([0.0, 0.0, -(0.05 - tips_past_tcp)]), atol=1e-9)
    np.testing.assert_allclose(own[0].position, corner + 0.5 * 0.0075, atol=1e-9)
    assert vgn[0].width == cfg.gripper.max_opening_m                       # VGN opens fully
    # VGN's network knows 7.5 mm voxels only
    coarse = Fusion(np.zeros((0, 3)), np.zeros((0, 3)), VgnGrid(grid, origin, 0.01))
    with pytest.raises(ConfigError, match=r"7\.50 mm voxels"):
        VgnDetector(_Peak(NetConfig.scaled(0.1)), cfg, settings, convention=VGN_CONVENTION).detect(coarse, [])


@needs_weights
def test_published_vgn_grasps_a_single_mushroom_at_its_grip_point() -> None:
    from mushroom_harvest.grasping.trial import GraspTrialSim
    from mushroom_harvest.perception.perceive import scan_scene

    seed = 50_009                                       # a held-out bed of benchmarks/grasp.py
    scene = generate_bed(1, seed=seed)
    res = scan_scene(scene, seed=seed)
    det = make_detector("vgn", weights=WEIGHTS)
    assert isinstance(det, VgnDetector) and det.convention == VGN_CONVENTION
    sel = select_target(det.detect(res.fusion, res.detections), res.detections)
    assert sel is not None, "no grasp of the published VGN matched the mushroom"
    truth = grip_point(scene.mushrooms[0])
    off = float(np.linalg.norm(sel.grasp.position - truth))
    assert off < TCP_TOLERANCE_M, f"TCP {off * 1e3:.1f} mm from the grip point"
    # the first look's conversion (the key map only, this project's conventions) misses the cap
    naive = replace(det, convention=PROJECT_CONVENTION, settings=VgnSettings())
    grasps = naive.detect(res.fusion, res.detections)
    assert all(float(np.linalg.norm(g.position - truth)) > 0.02 for g in grasps)
    with GraspTrialSim(scene) as trials:
        out = trials.run(sel.grasp)
    assert out.outcome == "success", out


# ----------------------------------------------------------------------------- grasp-eval


def test_grasp_eval_writes_its_json_and_refuses_bad_input(tmp_path: Path) -> None:
    scene = Scene(Bed(), (default_mushroom((0.03, -0.02, 0.0)),))
    bed = tmp_path / "bed.yaml"
    bed.write_text(yaml.safe_dump(scene.to_dict(), sort_keys=False))
    out = tmp_path / "eval"
    r = CliRunner().invoke(grasp_eval_cmd, ["--scene", str(bed), "--detector", "analytic", "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "grasp_eval.json").read_text())
    assert set(doc) == {"detector", "trials", "successes", "success_rate", "per_bed"}
    assert doc["detector"] == "analytic" and doc["trials"] == 1
    assert doc["per_bed"] == [{"scene": str(bed), "target_id": 0, "success": True, "reason": "success"}]
    assert doc["successes"] == 1 and doc["success_rate"] == 1.0
    assert "[1/1]" in r.output                                             # progress (stderr)
    bad = [(["--scene", str(tmp_path / "none.yaml")], "cannot read"),
           (["--scene", str(bed), "--weights", str(tmp_path / "w.pth")], "only the vgn detector"),
           (["--scene", str(bed), "--detector", "vgn", "--weights", str(bed)], "not a readable")]
    for args, words in bad:
        r = CliRunner().invoke(grasp_eval_cmd, [*args, "--out", str(tmp_path / "x")])
        assert isinstance(r.exception, ConfigError) and words in str(r.exception), (args, r.exception)
        assert "\n" not in str(r.exception)
    r = CliRunner().invoke(grasp_cmd, ["--scene", str(bed), "--weights", str(tmp_path / "w.pth"),
                                       "--out", str(tmp_path / "y")])
    assert isinstance(r.exception, ConfigError) and "only the vgn detector" in str(r.exception)
