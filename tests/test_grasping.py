"""Grasping (issue 6): VGN's network and checkpoint, its post-processing, the grasp trials that
label the data, the data format and training, the analytic detector, target selection and the
``grasp`` command."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mushroom_harvest.config import Config, ConfigError
from mushroom_harvest.grasping import Grasp, TargetSelection, make_detector, select_target
from mushroom_harvest.grasping.analytic import AnalyticDetector, grip_point
from mushroom_harvest.grasping.commands import grasp_cmd
from mushroom_harvest.grasping.data import (
    DataRecipe,
    GraspData,
    generate,
    load,
    sample_points,
    widest_run_middle,
    yaw_equivalents,
)
from mushroom_harvest.grasping.grasp import frame_from_approach, top_down_orientation
from mushroom_harvest.grasping.network import NetConfig, VgnNet, load_checkpoint, parameter_count, save_checkpoint
from mushroom_harvest.grasping.train import TrainSettings, make_batch, rotate_grid, scene_labels, train, vgn_loss
from mushroom_harvest.grasping.trial import GraspTrialSim
from mushroom_harvest.grasping.vgn import SHIPPED_CHECKPOINT, VgnDetector, VgnSettings, process, select
from mushroom_harvest.hand import TCP_OFFSET_M, top_down
from mushroom_harvest.perception.estimate import Detection
from mushroom_harvest.perception.fusion import Fusion, VgnGrid
from mushroom_harvest.planning.uproot import grip_point as bed_grip_point
from mushroom_harvest.scene import Bed, Scene, default_mushroom, generate_bed, single_mushroom_scene

# ----------------------------------------------------------------------------- the grasp value


def test_grasp_frame_matches_the_gripper_convention() -> None:
    tcp = np.array([0.01, -0.02, 0.04])
    for yaw in (0.0, 0.7):
        g = Grasp(tcp, top_down_orientation(yaw), 0.05, 0.5)
        flange = top_down(tcp, yaw)
        np.testing.assert_allclose(g.flange().position, flange.position, atol=1e-12)
        assert abs(abs(float(g.orientation @ flange.orientation)) - 1.0) < 1e-12
        np.testing.assert_allclose(g.approach, [0, 0, -1], atol=1e-12)
        # fingers close along world y turned by the yaw (the sign is the fingers' naming)
        assert abs(float(g.closing_axis @ [-math.sin(yaw), math.cos(yaw), 0.0])) == pytest.approx(1.0)
        np.testing.assert_allclose(np.linalg.norm(g.flange().position - tcp), TCP_OFFSET_M)
    d = Grasp(tcp, top_down_orientation(0.3), 0.05, 0.5).to_dict()
    assert set(d) == {"position", "orientation", "width", "quality"} and len(d["orientation"]) == 4
    # VGN's frame: z along the approach, x as close to world x as possible
    r = frame_from_approach(np.array([0.0, 0.6, -0.8]))
    np.testing.assert_allclose(r.apply([0, 0, 1]), [0.0, 0.6, -0.8], atol=1e-12)
    assert r.apply([1, 0, 0])[0] == pytest.approx(1.0)


# ----------------------------------------------------------------------------- network and checkpoint


def test_full_network_is_vgns_size_and_heads_are_well_formed() -> None:
    net = VgnNet()
    assert parameter_count(net) == pytest.approx(313_000, rel=0.01)   # VGN: 313k parameters
    small = VgnNet(NetConfig.scaled(0.25))
    q, r, w = small(torch.rand(2, 1, 40, 40, 40))
    assert q.shape == (2, 40, 40, 40) and r.shape == (2, 4, 40, 40, 40) and w.shape == (2, 40, 40, 40)
    assert float(q.detach().min()) > 0.0 and float(q.detach().max()) < 1.0
    np.testing.assert_allclose(r.norm(dim=1).detach().numpy(), 1.0, atol=1e-5)


def test_checkpoint_round_trip_and_bad_files(tmp_path: Path) -> None:
    net = VgnNet(NetConfig.scaled(0.25))
    path = tmp_path / "ck.pt"
    save_checkpoint(path, net, {"settings": {"epochs": 1}, "note": "test"})
    loaded, record = load_checkpoint(path)
    assert record["note"] == "test" and loaded.cfg == net.cfg
    x = torch.rand(1, 1, 40, 40, 40)
    for a, b in zip(net.eval()(x), loaded(x), strict=True):
        assert torch.equal(a, b)
    # truncated
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    # not a checkpoint at all
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    # a checkpoint whose configuration does not match its weights
    other = tmp_path / "other.pt"
    data = torch.load(path, weights_only=True)
    data["net"] = NetConfig.scaled(0.5).to_dict()
    torch.save(data, other)
    # a pickle that would run code when unpickled without weights_only
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self) -> tuple[Any, tuple[Path]]:
            return (Path.touch, (marker,))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "mushroom-harvest vgn v1", "x": Evil()}, evil)
    for bad, words in ((trunc, "not a readable"), (junk, "not a readable"), (other, "do not match"),
                       (evil, "weights-only"), (tmp_path / "missing.pt", "no such")):
        with pytest.raises(ConfigError) as exc:
            load_checkpoint(bad)
        assert words in str(exc.value) and "\n" not in str(exc.value), (bad, str(exc.value))
    assert not marker.exists()


def test_shipped_checkpoint_loads_weights_only_and_records_its_training() -> None:
    assert SHIPPED_CHECKPOINT.is_file() and SHIPPED_CHECKPOINT.stat().st_size < 2_000_000
    det = make_detector("vgn")
    assert isinstance(det, VgnDetector)
    rec = det.record
    assert rec["parameters"] == parameter_count(det.net)
    assert rec["settings"]["epochs"] >= rec["best_epoch"] >= 1
    assert rec["train_labels"] > 1000 and 0 < rec["train_positives"] < rec["train_labels"]
    with pytest.raises(ConfigError, match="must be one of"):
        make_detector("magic")


# ----------------------------------------------------------------------------- VGN post-processing


def test_process_masks_to_observed_free_space_and_width_limits() -> None:
    grid = np.zeros((40, 40, 40), dtype=np.float32)      # unobserved everywhere ...
    grid[:, :, :10] = 0.2                                 # ... but a solid block (inside) below z = 10
    grid[:, :, 10:14] = 0.8                               # and observed free space above its surface
    qual = np.ones_like(grid)
    width = np.full_like(grid, 4.0)                       # 3 cm at 7.5 mm voxels
    s = VgnSettings.vgn(sigma_vox=0.0)                    # VGN's mask: free space only
    out = process(grid, qual, width, 0.0075, s)
    assert out[:, :, 10:14].min() == 1.0                  # free space near the surface
    assert out[:, :, 14:16].min() == 1.0                  # up to two voxels into the unknown
    assert out[:, :, 16:].max() == 0.0 and out[:, :, :10].max() == 0.0   # far unknown, inside
    narrow = process(grid, qual, np.full_like(grid, 1.0), 0.0075, s)      # 7.5 mm < 1 cm
    assert narrow.max() == 0.0
    # this project's TCP lies between the pads, inside the cap: its mask reaches 4 voxels in
    ours = process(grid, qual, width, 0.0075, VgnSettings(sigma_vox=0.0))
    assert ours[:, :, 6:16].min() == 1.0
    assert ours[:, :, :6].max() == 0.0 and ours[:, :, 16:].max() == 0.0


def test_select_thresholds_and_suppresses_non_maxima() -> None:
    qual = np.zeros((40, 40, 40))
    qual[10, 10, 10], qual[11, 10, 10] = 0.97, 0.95       # a peak and its shoulder
    qual[30, 30, 30] = 0.93
    qual[20, 20, 20] = 0.5                                # below the threshold
    idx = select(qual, VgnSettings(threshold=0.9, nms_size=4))
    assert idx.tolist() == [[10, 10, 10], [30, 30, 30]]


def test_vgn_detector_reports_grasps_at_voxel_centres_in_the_world() -> None:
    class Fixed(VgnNet):
        """A network whose quality is one peak at voxel (20, 21, 9), rotation identity, width 4 voxels."""

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            q = torch.full((1, 40, 40, 40), 0.01)
            q[0, 20, 21, 9] = 1.0
            r = torch.zeros((1, 4, 40, 40, 40))
            r[:, 3] = 1.0
            return q, r, torch.full((1, 40, 40, 40), 4.0)

    grid = np.zeros((40, 40, 40), dtype=np.float32)
    grid[:, :, :8] = 0.2
    grid[:, :, 8:12] = 0.8
    origin = np.array([-0.15, -0.15, -0.05])
    fusion = Fusion(np.zeros((0, 3)), np.zeros((0, 3)), VgnGrid(grid, origin, 0.0075))
    det = VgnDetector(Fixed(NetConfig.scaled(0.1)), Config(), VgnSettings(sigma_vox=0.0, threshold=0.5, refine_vox=0))
    grasps = det.detect(fusion, [])
    assert len(grasps) == 1
    np.testing.assert_allclose(grasps[0].position, origin + (np.array([20, 21, 9]) + 0.5) * 0.0075)
    assert grasps[0].width == Config().gripper.max_opening_m
    # trained on trials that opened as the harvest does: the predicted 4 voxels (30 mm) plus 1 cm
    narrow = VgnDetector(Fixed(NetConfig.scaled(0.1)), Config(),
                         VgnSettings(sigma_vox=0.0, threshold=0.5, refine_vox=0, opening="width"))
    assert narrow.detect(fusion, [])[0].width == pytest.approx(4 * 0.0075 + 0.01)
    # a detection outside the cube gets the analytic grasp (the cube cannot see it)
    far = Detection(np.array([0.3, 0.0, 0.05]), np.array([0.0, 0.0, 1.0]), 0.045, 0.02, 0.9, 500)
    grasps = det.detect(fusion, [far])
    assert len(grasps) == 2 and any(np.allclose(g.position, grip_point(far)) for g in grasps)


# ----------------------------------------------------------------------------- grasp trials (labels)


def _single_grasp(dz: float = 0.0, yaw: float = 0.0, dx: float = 0.0) -> Grasp:
    spec = default_mushroom()
    return Grasp(bed_grip_point(spec) + np.array([dx, 0.0, dz]), top_down_orientation(yaw), 0.08, 1.0)


def test_centred_grasp_closes_holds_and_lifts_within_f_safe() -> None:
    cfg = Config()
    with GraspTrialSim(single_mushroom_scene(), cfg) as sim:
        out = sim.run(_single_grasp())
        assert out.outcome == "success", out
        assert out.mushroom_id == 0
        assert out.width_m == pytest.approx(default_mushroom().cap_diameter, abs=0.002)
        assert out.peak_force_N <= cfg.gripper.f_safe_N * 1.1
        # the same start state every time: a repeat is identical
        assert sim.run(_single_grasp()) == out
        assert sim.run(_single_grasp(dz=0.05)).outcome == "empty"          # closes above the cap
        assert sim.run(_single_grasp(dz=-0.045)).outcome == "collision"    # fingers in the casing
        assert sim.run(_single_grasp(dz=0.03)).outcome in ("slipped", "empty")   # pads on the dome only


def test_local_trials_give_the_whole_beds_outcomes_with_fewer_mushrooms() -> None:
    """Only the mushrooms near the hand take part in the close and lift: on a clustered bed the
    outcome of top-down grasps on every cap at two yaws is the whole bed's, while the bed each
    trial simulates holds fewer mushrooms. (A borderline contact can end differently: fingers
    pressing two caps apart at the speed where the close is judged finished; the benchmark
    ``grasp_trials.py`` counts how often over the data's trials.)"""
    from mushroom_harvest.scene import generate_bed

    cfg = Config()
    scene = generate_bed(7, seed=11)
    grasps = []
    for m in scene.mushrooms:
        tcp = bed_grip_point(m)
        grasps += [Grasp(tcp, top_down_orientation(yaw), 0.08, 1.0) for yaw in (0.3, 1.9)]
    with GraspTrialSim(scene, cfg, local=False) as whole, GraspTrialSim(scene, cfg) as local:
        a = [whole.run(g) for g in grasps]
        b = [local.run(g) for g in grasps]
        sizes = [len(key) for key in local._beds]
    assert [x.outcome for x in a] == [x.outcome for x in b]
    assert [x.mushroom_id for x in a] == [x.mushroom_id for x in b]
    assert sum(x.success for x in a) >= len(scene.mushrooms) // 2      # the grasps are not all failures
    assert sizes and max(sizes) < len(scene.mushrooms)


def test_a_grasp_that_needs_more_than_f_safe_to_hold_fails() -> None:
    """With f_safe at 0.3 N, friction 0.3 holds at most ~0.09 N: less than the cap's weight."""
    weak = Config().replace(gripper={"f_safe_N": 0.3})
    with GraspTrialSim(single_mushroom_scene(), weak) as sim:
        assert sim.run(_single_grasp()).outcome == "slipped"


def test_widest_run_middle_is_circular() -> None:
    assert widest_run_middle(np.array([0, 1, 1, 1, 0, 1], bool)) == 2
    assert widest_run_middle(np.array([1, 1, 0, 0, 0, 1], bool)) == 0   # the run 5, 0, 1 wraps round
    assert widest_run_middle(np.zeros(6, bool)) is None
    assert widest_run_middle(np.ones(6, bool)) == 3


def test_sample_points_prefers_mushrooms_and_upward_normals() -> None:
    rng = np.random.default_rng(0)
    pts = np.r_[np.c_[rng.uniform(-0.1, 0.1, (900, 2)), np.zeros(900)],
                np.c_[rng.uniform(-0.01, 0.01, (100, 2)), np.full(100, 0.05)]]
    nrm = np.tile([0.0, 0.0, 1.0], (1000, 1))
    nrm[-10:] = [0.0, 0.0, -1.0]                      # a few normals pointing down: never drawn
    p, n = sample_points(pts, nrm, 0.0, 400, 0.8, np.random.default_rng(1))
    assert len(p) == 400 and np.all(n[:, 2] > -0.1)
    share = float(np.mean(p[:, 2] > 0.012))
    assert 0.75 < share < 0.9                          # 0.8 by design, plus a few from the uniform draw


# ----------------------------------------------------------------------------- training


def test_quarter_turn_moves_grid_and_labels_together() -> None:
    res, v = 40, 0.0075
    origin = np.array([-0.15, -0.15, -0.05])
    pos = np.array([[0.05, 0.02, 0.03], [-0.08, 0.11, 0.0]])
    grid = np.zeros((res, res, res), dtype=np.float32)
    idx0 = np.floor((pos - origin) / v).astype(int)
    grid[tuple(idx0.T)] = [1.0, 2.0]
    quat = np.tile(top_down_orientation(0.0), (2, 1))
    data = GraspData(grid[None], origin[None], v, [pos], [quat], [np.array([0.04, 0.0])],
                     [np.array([1.0, 0.0])], [0])
    for turns in range(4):
        lab = scene_labels(data, 0, turns)
        g = rotate_grid(grid, turns)
        assert g[tuple(lab.index.T)].tolist() == [1.0, 2.0]
        closing = Rotation.from_quat(lab.quat[0, 0]).apply([0.0, 1.0, 0.0])
        want = Rotation.from_euler("z", turns * math.pi / 2).apply(Rotation.from_quat(quat[0]).apply([0.0, 1.0, 0.0]))
        np.testing.assert_allclose(closing, want, atol=1e-9)
        # the twin is the same grasp with the fingers swapped (pi about the approach)
        twin_closing = Rotation.from_quat(lab.quat[0, 1]).apply([0.0, 1.0, 0.0])
        np.testing.assert_allclose(twin_closing, -want, atol=1e-9)
    assert lab.width_vox[0] == pytest.approx(0.04 / v)


def test_yaw_equivalents_are_the_frames_each_trial_used() -> None:
    approach = np.array([0.3, -0.2, -0.93])
    yaws = np.arange(6) * np.pi / 6
    outcome = np.array([[1, 0, 0, 0, 4, 1],      # yaws 1-3 worked: the label is the middle one, yaw 2
                        [1, 1, 2, 3, 4, 5]])     # nothing worked: stored at yaw 0
    stored = np.stack([frame_from_approach(approach, yaws[2]).as_quat(), frame_from_approach(approach, 0.0).as_quat()])
    eq, ok = yaw_equivalents(stored, outcome, yaws)
    assert ok.tolist() == (outcome == 0).tolist()
    for p in range(2):
        for j, yaw in enumerate(yaws):
            want = frame_from_approach(approach, yaw).as_quat()
            assert abs(float(eq[p, j] @ want)) == pytest.approx(1.0, abs=1e-9)


def test_symmetric_loss_accepts_every_yaw_that_worked_and_no_other() -> None:
    """A label whose trials worked at yaws 0 and 60 deg (stored: yaw 0): a prediction at 60 deg
    is right for the symmetric loss and 60 deg wrong for VGN's; one at 120 deg (failed) is wrong
    for both."""
    res, v = 40, 0.0075
    origin = np.array([-0.15, -0.15, -0.05])
    yaws = np.arange(6) * np.pi / 6
    outcome = np.array([[0, 1, 0, 1, 1, 1]])
    stored = np.array([top_down_orientation(0.0)])
    eq, ok = yaw_equivalents(stored, outcome, yaws)
    data = GraspData(np.zeros((1, res, res, res), np.float32), origin[None], v, [np.array([[0.0, 0.0, 0.03]])],
                     [stored], [np.array([0.04])], [np.array([1.0])], [0], None, [eq], [ok])

    def rot_loss(yaw: float, symmetric: bool) -> tuple[float, float]:
        _, batch = make_batch(data, np.array([0]), None, "cpu", symmetric=symmetric)
        r = torch.tensor(top_down_orientation(yaw), dtype=torch.float32)[None]
        _, st = vgn_loss(torch.tensor([0.9]), r, torch.tensor([0.04 / v]), batch, 1.0, 1.0)
        return st["rot"], st["rot_deg"]

    assert rot_loss(np.pi / 3, True)[0] < 1e-6
    assert rot_loss(np.pi / 3, False)[0] == pytest.approx(1 - math.cos(np.pi / 6), abs=1e-5)
    assert rot_loss(np.pi / 3, False)[1] == pytest.approx(0.0, abs=0.1)    # rot_deg: to the nearest that worked
    for symmetric in (True, False):
        loss, deg = rot_loss(2 * np.pi / 3, symmetric)
        assert loss == pytest.approx(1 - math.cos(np.pi / 6), abs=1e-5) and deg == pytest.approx(60.0, abs=0.1)


@pytest.mark.slow
def test_data_generation_is_resumable_and_trains(tmp_path: Path) -> None:
    recipe = DataRecipe(scenes=2, points=4, yaws=2, max_mushrooms=3, views=3)
    r = generate(tmp_path, recipe, seed=5)
    assert r["generated"] == 2
    with np.load(tmp_path / "scene_00000.npz") as z:
        assert z["grid"].shape == (40, 40, 40) and z["position"].shape == (4, 3)
        assert z["orientation"].shape == (4, 4) and z["trial_outcome"].shape == (4, 2)
        np.testing.assert_allclose(np.linalg.norm(z["orientation"], axis=1), 1.0)
        assert set(np.unique(z["label"])) <= {0, 1}
        # a label is positive exactly when one of its yaws succeeded
        assert np.array_equal(z["label"] == 1, (z["trial_outcome"] == 0).any(axis=1))
    first = (tmp_path / "scene_00001.npz").read_bytes()
    (tmp_path / "scene_00001.npz").unlink()
    again = generate(tmp_path, recipe, seed=5)
    assert again == {**again, "generated": 1, "skipped": 1}
    with np.load(tmp_path / "scene_00001.npz") as a, np.load(__import__("io").BytesIO(first)) as b:
        assert np.array_equal(a["grid"], b["grid"]) and np.array_equal(a["position"], b["position"])
    with pytest.raises(ConfigError, match="another recipe"):
        generate(tmp_path, DataRecipe(scenes=2, points=5, yaws=2, max_mushrooms=3, views=3), seed=5)
    data = load(tmp_path)
    assert len(data) == 2
    if sum(float(x.sum()) for x in data.label) in (0.0, 8.0):
        pytest.skip("the two tiny scenes hold only one class")
    ck = tmp_path / "ck.pt"
    rec = train(tmp_path, ck, TrainSettings(epochs=1, batch_scenes=2, width_scale=0.25, val_fraction=0.0))
    net, record = load_checkpoint(ck)
    assert record["settings"]["width_scale"] == 0.25 and net.cfg == NetConfig.scaled(0.25)
    assert rec["train_labels"] == 8


def test_cap_recipe_opens_as_the_harvest_and_old_data_resumes(tmp_path: Path) -> None:
    """``opening: cap`` opens the trials' hand as the harvest does on the nearest mushroom; a data
    folder written before the field existed resumes as VGN's (``full``) recipe and refuses ``cap``."""
    import json

    from mushroom_harvest.grasping.data import trial_opening_m
    from mushroom_harvest.task import grasp_opening_m

    cfg = Config()
    scene = generate_bed(3, seed=11, cluster_probability=1.0)
    near = scene.mushrooms[1]
    point = near.cap_base_centre + np.array([0.003, 0.0, 0.01])
    assert trial_opening_m(scene, point, "full", cfg) == cfg.gripper.max_opening_m
    assert trial_opening_m(scene, point, "cap", cfg) == pytest.approx(grasp_opening_m(near))
    with pytest.raises(ConfigError, match="--opening"):
        DataRecipe(opening="half").check()
    recipe = DataRecipe(scenes=1, points=4, yaws=2, max_mushrooms=3, views=3)
    old = {k: v for k, v in asdict(recipe).items() if k != "opening"}
    (tmp_path / "meta.json").write_text(json.dumps({"format": "mushroom-harvest grasp data v1", "recipe": old,
                                                    "seed": 5}))
    (tmp_path / "scene_00000.npz").write_bytes(b"")    # present: nothing left to generate
    assert generate(tmp_path, recipe, seed=5)["skipped"] == 1
    with pytest.raises(ConfigError, match="another recipe"):
        generate(tmp_path, replace(recipe, opening="cap"), seed=5)


def test_training_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="epochs"):
        TrainSettings(epochs=0).check()
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA"):
            TrainSettings(device="cuda").check()


def test_training_fits_a_learnable_rule(tmp_path: Path) -> None:
    """Labels that depend on the grid (success over a block, failure over the floor), on 16^3
    grids to keep it quick: a few epochs must get them clearly right."""
    res, v = 16, 0.01
    rng = np.random.default_rng(0)
    origin = np.array([-0.08, -0.08, -0.02])
    for s in range(6):
        g = np.zeros((res, res, res), dtype=np.float32)
        g[:, :, :3] = 0.2
        g[:, :, 3:5] = 0.8
        cx, cy = rng.integers(4, 12, 2)
        g[cx - 2:cx + 2, cy - 2:cy + 2, :7] = 0.2
        g[cx - 2:cx + 2, cy - 2:cy + 2, 7:9] = 0.8
        on = np.c_[rng.integers(-2, 2, (16, 2)) + np.array([cx, cy]), np.full(16, 7)]
        off = np.c_[rng.integers(0, res, (16, 2)), np.full(16, 3)]
        off = off[(np.abs(off[:, 0] - cx + 0.5) > 2) | (np.abs(off[:, 1] - cy + 0.5) > 2)]
        idx = np.r_[on, off]
        y = np.r_[np.ones(len(on)), np.zeros(len(off))].astype(np.int8)
        np.savez(tmp_path / f"scene_{s:05d}.npz", grid=g, origin=origin, voxel_m=v, position=origin + (idx + 0.5) * v,
                 orientation=np.tile(top_down_orientation(0.0), (len(idx), 1)), width=0.04 * y, label=y)
    rec = train(tmp_path, tmp_path / "ck.pt", TrainSettings(epochs=30, batch_scenes=2, width_scale=0.5,
                                                            val_fraction=0.0, lr=1e-2, augment=False))
    first, last = rec["history"][0], rec["history"][-1]
    assert last["train_loss"] < 0.5 * first["train_loss"], (first, last)
    assert last["train_accuracy"] > 0.9, last
    net, _ = load_checkpoint(tmp_path / "ck.pt")
    assert net.cfg.resolution == res


# ----------------------------------------------------------------------------- analytic detector


def _cap_cloud(centre_xy: tuple[float, float], d: float = 0.045, top: float = 0.05, n: int = 600,
               seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = d / 2.0 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    z = top - 0.02 * (r / (d / 2.0)) ** 2
    return np.c_[centre_xy[0] + r * np.cos(phi), centre_xy[1] + r * np.sin(phi), z]


def _det(xy: tuple[float, float], d: float = 0.045, top: float = 0.05, score: float = 0.9) -> Detection:
    return Detection(np.array([xy[0], xy[1], top]), np.array([0.0, 0.0, 1.0]), d, 0.02, score, 600)


@pytest.mark.parametrize("angle_deg", [0.0, 60.0, 135.0])
def test_analytic_yaw_closes_away_from_a_touching_neighbour(angle_deg: float) -> None:
    a = math.radians(angle_deg)
    nb = (0.046 * math.cos(a), 0.046 * math.sin(a))
    cloud = np.r_[_cap_cloud((0.0, 0.0)), _cap_cloud(nb, seed=1)]
    fusion = Fusion(cloud, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)), VgnGrid(np.zeros((40, 40, 40), np.float32),
                                                                             np.array([-0.15, -0.15, -0.05]), 0.0075))
    grasps = AnalyticDetector(Config()).detect(fusion, [_det((0.0, 0.0)), _det(nb)])
    g = next(g for g in grasps if np.linalg.norm(g.position[:2]) < 1e-9)
    np.testing.assert_allclose(g.position, grip_point(_det((0.0, 0.0))))
    np.testing.assert_allclose(g.approach, [0.0, 0.0, -1.0], atol=1e-12)
    toward = np.array([math.cos(a), math.sin(a), 0.0])
    assert abs(float(g.closing_axis @ toward)) < math.sin(math.radians(10.0))   # fingers beside, not into, it
    assert g.width == pytest.approx(0.045 + 0.01)
    assert g.quality == pytest.approx(0.9)


def test_analytic_detector_grasps_a_real_scan() -> None:
    from mushroom_harvest.perception.perceive import scan_scene

    scene = single_mushroom_scene()
    res = scan_scene(scene, seed=3)
    grasps = make_detector("analytic").detect(res.fusion, res.detections)
    assert len(grasps) == 1
    np.testing.assert_allclose(grasps[0].position, bed_grip_point(scene.mushrooms[0]), atol=0.003)
    with GraspTrialSim(scene) as sim:
        assert sim.run(grasps[0]).success


# ----------------------------------------------------------------------------- target selection


def test_select_target_matches_the_best_grasp_to_the_nearest_cap() -> None:
    dets = [_det((0.0, 0.0)), _det((0.06, 0.0))]
    on0 = Grasp(grip_point(dets[0]), top_down_orientation(0.0), 0.055, 0.80)
    on1 = Grasp(grip_point(dets[1]) + np.array([0.004, 0.0, 0.0]), top_down_orientation(0.0), 0.055, 0.90)
    casing = Grasp(np.array([0.2, 0.2, 0.01]), top_down_orientation(0.0), 0.055, 0.99)
    sel = select_target([on0, casing, on1], dets)
    assert isinstance(sel, TargetSelection)
    assert (sel.mushroom_index, sel.grasp_index) == (1, 2)
    assert sel.distance_m == pytest.approx(0.004)
    assert sel.scores["passed_over"] == 1 and "mushroom 1" in sel.reason
    assert select_target([on0, casing, on1], dets, mushroom_index=0).grasp_index == 0
    assert select_target([casing], dets) is None
    assert select_target([], dets) is None
    assert json.loads(json.dumps(sel.to_dict()))["grasp_index"] == 2


# ----------------------------------------------------------------------------- the command


@pytest.mark.slow
def test_grasp_command_writes_grasps_target_and_picture(tmp_path: Path) -> None:
    import yaml

    scene = Scene(Bed(), (default_mushroom((0.05, 0.02, 0.0)), replace(default_mushroom((-0.06, -0.03, 0.0)), id=1)))
    bed = tmp_path / "bed.yaml"
    bed.write_text(yaml.safe_dump(scene.to_dict(), sort_keys=False))
    for detector in ("analytic", "vgn"):
        out = tmp_path / detector
        r = CliRunner().invoke(grasp_cmd, ["--scene", str(bed), "--detector", detector, "--out", str(out)])
        assert r.exit_code == 0, r.output
        doc = json.loads((out / "grasps.json").read_text())
        assert set(doc) == {"grasps", "target"}
        assert all(set(g) == {"position", "orientation", "width", "quality"} for g in doc["grasps"])
        q = [g["quality"] for g in doc["grasps"]]
        assert q == sorted(q, reverse=True)
        dets = json.loads((out / "detections.json").read_text())["mushrooms"]
        assert len(dets) == 2
        if detector == "analytic":
            assert doc["target"] is not None
        if doc["target"] is not None:
            t = doc["target"]
            g = doc["grasps"][t["grasp_index"]]
            apex = np.array(dets[t["mushroom_index"]]["apex"])
            assert np.linalg.norm(np.array(g["position"][:2]) - apex[:2]) < 0.0225
        assert (out / "grasps.png").stat().st_size > 10_000
    r = CliRunner().invoke(grasp_cmd, ["--scene", str(bed), "--detector", "vgn", "--checkpoint",
                                       str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x")])
    assert isinstance(r.exception, ConfigError) and "no such VGN checkpoint" in str(r.exception)



def test_heads_at_labelled_voxels_equal_the_full_forward_pass() -> None:
    net = VgnNet(NetConfig.scaled(0.5))
    x = torch.rand(2, 1, 40, 40, 40)
    q, r, w = net(x)
    b, i, j, k = (torch.tensor(v) for v in ([0, 1, 1, 0], [0, 5, 39, 20], [3, 39, 0, 20], [1, 2, 39, 0]))
    q2, r2, w2 = net.heads_at(net.features(x), b, i, j, k)
    torch.testing.assert_close(q2, q[b, i, j, k], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(r2, r[b, :, i, j, k], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(w2, w[b, i, j, k], atol=1e-6, rtol=1e-5)


def test_free_space_failures_lie_out_of_every_fingers_reach() -> None:
    from scipy import ndimage

    from mushroom_harvest.grasping.data import GraspData
    from mushroom_harvest.grasping.train import FREE_REACH_M, free_space_failures
    from mushroom_harvest.grasping.vgn import free_space_mask

    v, origin = 0.0075, np.array([-0.15, -0.15, -0.05])
    z = origin[2] + (np.arange(40) + 0.5) * v
    grid = np.zeros((40, 40, 40), dtype=np.float32)
    grid[:, :, z < 0.0] = 0.2                     # the casing (inside) ...
    grid[:, :, (z > 0.0) & (z < 0.03)] = 0.8      # ... and the free band over it
    cap = (slice(18, 24), slice(18, 24), (z > 0.0) & (z < 0.05))
    grid[cap] = 0.2                               # a cap 6 x 6 voxels, 5 cm tall
    data = GraspData(grid[None], origin[None], v, [np.zeros((0, 3))], [np.zeros((0, 4))], [np.zeros(0)],
                     [np.zeros(0)], [0], np.array([0.0]))
    pos = free_space_failures(data, 0)
    assert len(pos) > 100
    idx = np.floor((pos - origin) / v).astype(int)
    assert free_space_mask(grid)[tuple(idx.T)].all()
    body = np.zeros_like(grid, dtype=bool)
    body[cap] = True
    cap_pts = origin + (np.argwhere(body) + 0.5) * v
    nearest = np.min(np.linalg.norm(pos[:, None, :] - cap_pts[None, :, :], axis=2), axis=1)
    assert nearest.min() > FREE_REACH_M
    # and it is the whole free band beyond the reach, not a sample of it
    dist = ndimage.distance_transform_edt(~body) * v
    assert len(pos) == int((free_space_mask(grid) & (dist > FREE_REACH_M)).sum())
