"""Training VGN on the grasp data (``data.py``), made to use a CPU well.

VGN trains on one labelled voxel per grid (a batch of 32 grids gives 32 labels). Every scene
here carries ``points`` labelled grasps, so one forward pass of a grid trains all of them: a batch
of ``batch_scenes`` grids gives ``batch_scenes * points`` labels for the price of the grids.

- Loss (VGN): binary cross-entropy on quality at each label's voxel; for successes also
  ``1 - |<q, q*>|`` on the quaternion, the minimum over the two symmetric targets (the grasp and
  the same grasp rotated by pi about its approach: the fingers swapped), plus ``0.01 *`` the
  squared width error in voxels.
- Symmetric orientation loss (``rotation_loss="symmetric"``, the default): a button cap is round
  about its stem, so on a single cap every yaw of a top-down grasp works, and VGN's label (the
  middle of the widest run of successful yaws) is one arbitrary pick from a circle of right
  answers; regressing to it averages them (the VGN loss's validation error stayed ~64 deg). Here
  a success's target set is every yaw that succeeded in its trials, each with its pi twin (the
  data keeps every yaw's outcome, ``data.yaw_equivalents``), and the loss is the minimum of
  ``1 - |<q, q*>|`` over that set: any working yaw is right, a failed yaw is not. With 6 yaws 30
  deg apart an answer between two working yaws costs at most ``1 - cos(7.5 deg)`` = 0.009.
  ``rotation_loss="vgn"`` is VGN's loss (label and twin only). Both report ``rot_deg``: the
  angle from the predicted orientation to the nearest grasp that worked, the same yardstick for
  both, and ``rot_label_deg``, the angle to the stored label (VGN's yardstick).
- Balance: VGN discards negatives; here all are kept and each class is weighted by half the
  inverse of its share, the same expectation.
- Only the labelled voxels go through the heads (``VgnNet.heads_at``, equal to the full
  forward pass there): the three 5^3 heads over all 40^3 voxels are most of a forward pass.
- Free-space failures: VGN's grasp points all start on a surface, so no label ever lies in the
  open air over bare casing, where inference still looks (VGN's mask keeps every voxel of free
  space near a surface, the casing's included), and the network is free to rate it well. Each
  grid therefore also gets ``free_negatives`` voxels drawn from that mask more than
  ``FREE_REACH_M`` from every voxel of a mushroom (above ``MUSHROOM_MIN_HEIGHT_M``), labelled
  failures: no finger of the open hand (4 cm half-opening, 2 cm wide, 54 mm long) reaches a cap
  from there, whatever the orientation, so the trial could only end ``empty`` or ``collision``.
- Augmentation: a random rotation of the grid by a multiple of 90 deg about z (exact on the voxel
  grid, no resampling; the cube is centred on the bed) with the labels' positions and
  orientations rotated to match.
- Validation: a seeded ``val_fraction`` of the scenes, never trained on; the checkpoint keeps the
  epoch with the lowest validation loss (free-space failures included) and carries the network's
  shape, these settings and the history.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as fn
from scipy import ndimage
from scipy.spatial.transform import Rotation

from ..config import ConfigError
from .data import MUSHROOM_MIN_HEIGHT_M, GraspData, load
from .network import NetConfig, VgnNet, parameter_count, save_checkpoint
from .vgn import free_space_mask

FREE_REACH_M = 0.07   # beyond this from every cap voxel no finger of the open hand touches a cap
ROTATION_LOSSES = ("symmetric", "vgn")
STAT_KEYS = ("rot", "rot_deg", "rot_label_deg", "width_vox", "n", "correct", "tp", "pp", "p")
MASKED_LOSS = 2.0     # above any 1 - |<q, q*>| (at most 1): a target that is not in a label's set


@dataclass(frozen=True)
class TrainSettings:
    """How a checkpoint is trained (stored in it)."""

    epochs: int = 40
    batch_scenes: int = 4
    lr: float = 1e-3              # Adam (VGN: 3e-4 at one label per grid)
    val_fraction: float = 0.1
    width_scale: float = 1.0      # 1.0: VGN's filters (313k parameters)
    augment: bool = True
    seed: int = 0
    device: str = "cpu"
    threads: int = 0              # torch CPU threads; 0 keeps torch's default
    free_negatives: int = 32      # free-space failures added per grid (see the module docstring)
    rotation_loss: str = "symmetric"   # "symmetric": min over every yaw that worked; "vgn": label + twin

    def check(self) -> None:
        if self.epochs < 1 or self.batch_scenes < 1:
            raise ConfigError(f"train-vgn: --epochs = {self.epochs}, --batch-scenes = {self.batch_scenes}: "
                              f"must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"train-vgn: --val-fraction = {self.val_fraction}: must be in [0, 1)")
        if not self.lr > 0.0 or not self.width_scale > 0.0:
            raise ConfigError(f"train-vgn: --lr = {self.lr}, --width-scale = {self.width_scale}: must be > 0")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"train-vgn: --device {self.device}: CUDA is not available in this torch build")
        if self.rotation_loss not in ROTATION_LOSSES:
            raise ConfigError(f"train-vgn: --rotation-loss {self.rotation_loss}: must be one of {ROTATION_LOSSES}")
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ConfigError(f"train-vgn: --device {self.device}: must be cpu or cuda[:N]")


@dataclass
class Labels:
    """The labels of one scene in grid terms."""

    index: np.ndarray      # (N, 3) int voxel index
    label: np.ndarray      # (N,) float 0/1
    quat: np.ndarray       # (N, K, 4) the accepted orientations (each with its pi-about-z twin)
    width_vox: np.ndarray  # (N,) width in voxels
    accept: np.ndarray     # (N, K) bool: which of ``quat`` count for the loss
    label_quat: np.ndarray  # (N, 2, 4) the stored label and its twin (VGN's yardstick)


def free_space_failures(data: GraspData, s: int) -> np.ndarray:
    """World positions (F, 3) of scene ``s``'s voxels in VGN's free-space mask that lie more than
    ``FREE_REACH_M`` from every mushroom voxel: grasps there cannot touch a cap."""
    grid = data.grids[s]
    v = data.voxel_m
    casing = 0.0 if data.casing_z is None else float(data.casing_z[s])
    z = data.origins[s][2] + (np.arange(grid.shape[2]) + 0.5) * v
    body = (grid > 1e-3) & (grid < 0.5) & (z[None, None, :] > casing + MUSHROOM_MIN_HEIGHT_M)
    dist = ndimage.distance_transform_edt(~body) * v if body.any() else np.full(grid.shape, np.inf)
    idx = np.argwhere(free_space_mask(grid) & (dist > FREE_REACH_M))
    return data.origins[s] + (idx + 0.5) * v


def scene_labels(data: GraspData, s: int, quarter_turns: int = 0, extra_failures: np.ndarray | None = None,
                 symmetric: bool = False) -> Labels:
    """Scene ``s``'s labels (plus ``extra_failures``, world positions labelled failures), rotated
    with the grid by ``quarter_turns`` x 90 deg about z. ``symmetric``: every yaw that worked is
    an accepted orientation (``data.equivalent``), else the label only (both with twins)."""
    res = data.grids.shape[1]
    v = data.voxel_m
    centre = data.origins[s] + 0.5 * res * v
    rz = Rotation.from_euler("z", quarter_turns * math.pi / 2.0)
    pos0, ori0, lab0, wid0 = data.position[s], data.orientation[s], data.label[s], data.width[s]
    if symmetric and data.equivalent is not None and data.succeeded is not None:
        cand0, ok0 = data.equivalent[s], data.succeeded[s]
    else:
        cand0, ok0 = ori0[:, None, :], np.ones((len(ori0), 1), dtype=bool)
    if extra_failures is not None and len(extra_failures):
        f = len(extra_failures)
        pos0 = np.concatenate([pos0, extra_failures])
        ori0 = np.concatenate([ori0, np.tile([0.0, 0.0, 0.0, 1.0], (f, 1))])
        cand0 = np.concatenate([cand0, np.tile([0.0, 0.0, 0.0, 1.0], (f, cand0.shape[1], 1))])
        ok0 = np.concatenate([ok0, np.zeros((f, ok0.shape[1]), dtype=bool)])
        ok0[len(ok0) - f:, 0] = True   # failures carry no orientation loss; one entry keeps the min finite
        lab0 = np.concatenate([lab0, np.zeros(f, dtype=lab0.dtype)])
        wid0 = np.concatenate([wid0, np.zeros(f)])
    pos = rz.apply(pos0 - centre) + centre
    idx = np.floor((pos - data.origins[s]) / v).astype(int)
    inside = np.all((idx >= 0) & (idx < res), axis=1)
    n, k = cand0.shape[:2]
    if n == 0:
        quat, label_quat = np.zeros((0, 2 * k, 4)), np.zeros((0, 2, 4))
    else:
        flip = Rotation.from_euler("z", math.pi)
        cand = rz * Rotation.from_quat(cand0.reshape(-1, 4))
        quat = np.concatenate([cand.as_quat().reshape(n, k, 4), (cand * flip).as_quat().reshape(n, k, 4)], axis=1)
        ori = rz * Rotation.from_quat(ori0)
        label_quat = np.stack([ori.as_quat(), (ori * flip).as_quat()], axis=1)
    accept = np.concatenate([ok0, ok0], axis=1)
    return Labels(idx[inside], lab0[inside], quat[inside], wid0[inside] / v, accept[inside], label_quat[inside])


def angle_deg(r: torch.Tensor, targets: torch.Tensor, accept: torch.Tensor | None = None) -> torch.Tensor:
    """Rotation angle (deg) from each quaternion ``r`` (N, 4) to the nearest of its ``targets``
    (N, K, 4) (those with ``accept``): ``2 acos |<r, q*>|``."""
    dot = torch.abs((r[:, None, :] * targets).sum(-1))
    if accept is not None:
        dot = torch.where(accept, dot, torch.zeros_like(dot))
    return torch.rad2deg(2.0 * torch.acos(dot.max(1).values.clamp(max=1.0)))


def rotate_grid(grid: np.ndarray, quarter_turns: int) -> np.ndarray:
    """The grid rotated by ``quarter_turns`` x 90 deg about z through the cube's centre
    (``np.rot90`` over the x, y axes: voxel (i, j) goes to (-j, i) about the centre)."""
    return np.ascontiguousarray(np.rot90(grid, quarter_turns, axes=(0, 1)))


def split_scenes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    n_val = round(val_fraction * n) if n > 1 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def vgn_loss(q: torch.Tensor, r: torch.Tensor, w: torch.Tensor, batch: dict[str, torch.Tensor],
             pos_weight: float, neg_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """VGN's loss on the heads' values at the labelled voxels of a batch (quality (N,),
    quaternion (N, 4), width (N,) in voxels), the orientation term the minimum over the batch's
    accepted orientations (the label and its twin, or every yaw that worked; module docstring)."""
    y = batch["label"]
    q = q.clamp(1e-6, 1 - 1e-6)
    l_q = fn.binary_cross_entropy(q, y, reduction="none")
    per_target = 1.0 - torch.abs((r[:, None, :] * batch["quat"]).sum(-1))
    l_r = torch.where(batch["accept"], per_target, torch.full_like(per_target, MASKED_LOSS)).min(1).values
    l_w = (w - batch["width"]) ** 2
    weight = torch.where(y > 0.5, torch.full_like(y, pos_weight), torch.full_like(y, neg_weight))
    per = weight * l_q + y * weight * (l_r + 0.01 * l_w)
    loss = per.sum() / weight.sum().clamp(min=1e-9)
    with torch.no_grad():
        pos = y > 0.5
        stats = {"qual": float((weight * l_q).sum() / weight.sum()),
                 "rot": float(l_r[pos].mean()) if pos.any() else 0.0,
                 "rot_deg": float(angle_deg(r[pos], batch["all_quat"][pos], batch["all_accept"][pos]).mean())
                 if pos.any() else 0.0,
                 "rot_label_deg": float(angle_deg(r[pos], batch["label_quat"][pos]).mean()) if pos.any() else 0.0,
                 "width_vox": float(torch.sqrt(l_w[pos].mean())) if pos.any() else 0.0,
                 "n": float(len(y)), "correct": float(((q > 0.5) == pos).float().sum()),
                 "tp": float(((q > 0.5) & pos).float().sum()), "pp": float((q > 0.5).float().sum()),
                 "p": float(pos.float().sum())}
    return loss, stats


def make_batch(data: GraspData, scenes: np.ndarray, rng: np.random.Generator | None, device: str,
               free: dict[int, np.ndarray] | None = None, n_free: int = 0,
               symmetric: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A batch of grids and all their labels; ``free`` (scene -> free-space failure positions)
    adds ``n_free`` of them per grid (random with ``rng``, the first ones without). ``quat`` and
    ``accept`` are what the loss accepts (``symmetric`` or not); ``all_quat`` and ``all_accept``
    every yaw that worked (the ``rot_deg`` yardstick), ``label_quat`` the label and its twin."""
    grids, parts = [], []
    for n, s in enumerate(scenes):
        turns = int(rng.integers(4)) if rng is not None else 0
        grids.append(rotate_grid(data.grids[s], turns))
        extra = None
        if free is not None and n_free > 0 and len(free[int(s)]):
            cand = free[int(s)]
            pick = rng.choice(len(cand), min(n_free, len(cand)), replace=False) if rng is not None else \
                np.linspace(0, len(cand) - 1, min(n_free, len(cand))).astype(int)
            extra = cand[pick]
        lab = scene_labels(data, int(s), turns, extra, symmetric)
        every = lab if symmetric else scene_labels(data, int(s), turns, extra, True)
        parts.append((n, lab, every))
    x = torch.from_numpy(np.stack(grids)[:, None]).to(device)
    idx = np.concatenate([lab.index for _, lab, _ in parts]).reshape(-1, 3)
    bidx = np.concatenate([np.full(len(lab.label), n) for n, lab, _ in parts]).astype(int)

    def cat(name: str, which: int = 1, dtype: type = np.float32) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([getattr(p[which], name) for p in parts]).astype(dtype))

    batch = {"b": torch.from_numpy(bidx), "i": torch.from_numpy(idx[:, 0]), "j": torch.from_numpy(idx[:, 1]),
             "k": torch.from_numpy(idx[:, 2]), "label": cat("label"), "quat": cat("quat"),
             "accept": cat("accept", dtype=bool), "all_quat": cat("quat", 2), "all_accept": cat("accept", 2, bool),
             "label_quat": cat("label_quat"), "width": cat("width_vox")}
    return x, {k: v.to(device) for k, v in batch.items()}


def _heads(net: VgnNet, x: torch.Tensor, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The heads at the labelled voxels only (``VgnNet.heads_at``: the same values as the full
    forward pass there, at under half its cost)."""
    return net.heads_at(net.features(x), batch["b"], batch["i"], batch["j"], batch["k"])


def _summary(agg: dict[str, float], loss: float, batches: int) -> dict[str, float]:
    return {"loss": loss / max(batches, 1), "accuracy": agg["correct"] / max(agg["n"], 1.0),
            "precision": agg["tp"] / max(agg["pp"], 1.0), "recall": agg["tp"] / max(agg["p"], 1.0),
            "rot": agg["rot"] / max(batches, 1), "rot_deg": agg["rot_deg"] / max(batches, 1),
            "rot_label_deg": agg["rot_label_deg"] / max(batches, 1), "width_vox": agg["width_vox"] / max(batches, 1)}


def train(data_dir: str | Path, out: str | Path, settings: TrainSettings,
          progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train VGN on a grasp data set and write the checkpoint (the best validation epoch)."""
    settings.check()
    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    data = load(data_dir)
    train_s, val_s = split_scenes(len(data), settings.val_fraction, settings.seed)
    if len(train_s) == 0:
        raise ConfigError(f"{data_dir}: {len(data)} scene(s) leave none to train on")
    labels = np.concatenate([data.label[s] for s in train_s])
    n_pos, n_neg = float(labels.sum()), float(len(labels) - labels.sum())
    if n_pos == 0 or n_neg == 0:
        raise ConfigError(f"{data_dir}: the training scenes hold {int(n_pos)} successes and {int(n_neg)} failures; "
                          f"both are needed")
    pos_w, neg_w = 0.5 * len(labels) / n_pos, 0.5 * len(labels) / n_neg
    free = {int(s): free_space_failures(data, int(s)) for s in range(len(data))} if settings.free_negatives else None
    net = VgnNet(NetConfig.scaled(settings.width_scale, data.grids.shape[1])).to(settings.device)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr)
    history: list[dict[str, float]] = []
    best: tuple[float, dict[str, torch.Tensor], int] | None = None
    t0 = time.perf_counter()
    for epoch in range(settings.epochs):
        net.train()
        order = rng.permutation(train_s)
        agg = dict.fromkeys(STAT_KEYS, 0.0)
        total, nb = 0.0, 0
        for start in range(0, len(order), settings.batch_scenes):
            x, batch = make_batch(data, order[start:start + settings.batch_scenes],
                                  rng if settings.augment else None, settings.device, free, settings.free_negatives,
                                  settings.rotation_loss == "symmetric")
            if len(batch["label"]) == 0:
                continue
            loss, st = vgn_loss(*_heads(net, x, batch), batch, pos_w, neg_w)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach())
            nb += 1
            for key in agg:
                agg[key] += st[key]
        row = {"epoch": float(epoch + 1), **{f"train_{k}": v for k, v in _summary(agg, total, nb).items()}}
        if len(val_s):
            row.update({f"val_{k}": v for k, v in evaluate(net, data, val_s, pos_w, neg_w, settings).items()})
            if free is not None:
                row.update({f"valfree_{k}": v for k, v in
                            evaluate(net, data, val_s, pos_w, neg_w, settings, free).items()})
        row["wall_s"] = time.perf_counter() - t0
        history.append(row)
        score = row.get("valfree_loss", row.get("val_loss", row["train_loss"]))
        if best is None or score < best[0]:
            best = (score, {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}, epoch + 1)
        if progress:
            progress(" ".join(f"{k} {v:.4g}" for k, v in row.items()))
    assert best is not None
    net.load_state_dict(best[1])
    meta = Path(data_dir) / "meta.json"
    recipe = json.loads(meta.read_text()).get("recipe", {}) if meta.is_file() else {}
    record = {"settings": asdict(settings), "data_dir": str(data_dir), "scenes": len(data),
              "opening": recipe.get("opening", "full"),
              "train_scenes": len(train_s), "val_scenes": len(val_s), "train_labels": len(labels),
              "train_positives": int(n_pos), "parameters": parameter_count(net), "best_epoch": best[2],
              "wall_s": time.perf_counter() - t0, "torch": str(torch.__version__),
              "history": [{k: float(v) for k, v in row.items()} for row in history]}
    save_checkpoint(out, net.cpu(), record)
    return record


@torch.no_grad()
def evaluate(net: VgnNet, data: GraspData, scenes: np.ndarray, pos_w: float, neg_w: float,
             settings: TrainSettings, free: dict[int, np.ndarray] | None = None) -> dict[str, float]:
    """Loss and accuracy on ``scenes``' simulated labels (with ``free``: on their free-space
    failures as well)."""
    net.eval()
    agg = dict.fromkeys(STAT_KEYS, 0.0)
    total, nb = 0.0, 0
    for start in range(0, len(scenes), settings.batch_scenes):
        x, batch = make_batch(data, scenes[start:start + settings.batch_scenes], None, settings.device, free,
                              settings.free_negatives, settings.rotation_loss == "symmetric")
        if len(batch["label"]) == 0:
            continue
        loss, st = vgn_loss(*_heads(net, x, batch), batch, pos_w, neg_w)
        total += float(loss)
        nb += 1
        for key in agg:
            agg[key] += st[key]
    return _summary(agg, total, nb)
