"""The orientation error of VGN trained with VGN's loss against the symmetric loss, on the same
data, from the checkpoints' own training records (JSON out).

    .venv/bin/python benchmarks/vgn_orientation.py --vgn VGN_LOSS.pt --symmetric SYMMETRIC.pt \
        [--out benchmarks/results/vgn_orientation.json]

Both checkpoints are ``train-vgn`` outputs on one data folder (``--rotation-loss vgn`` and
``symmetric``, same seed, split and settings otherwise). Per epoch, on the validation scenes'
successes: ``rot_deg``, the angle from the predicted orientation to the nearest grasp that worked
in the trials (the same yardstick for both losses), and ``rot_label_deg``, the angle to the
stored label and its twin (VGN's). Compared at the epochs both ran and at each run's best epoch.
Then each shipped (best-epoch) network on the validation successes: the median of ``rot_deg``
and of its approach part, the angle between the predicted approach axis and the nearest working
grasp's, and how far from vertical the labels' approaches are.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mushroom_harvest.grasping.data import load
from mushroom_harvest.grasping.network import load_checkpoint
from mushroom_harvest.grasping.train import _heads, make_batch, split_scenes


def curve(record: dict[str, Any]) -> list[dict[str, float]]:
    return [{"epoch": int(r["epoch"]), "val_rot_deg": round(r["val_rot_deg"], 2),
             "val_rot_label_deg": round(r["val_rot_label_deg"], 2), "val_loss": round(r["val_loss"], 4),
             "val_accuracy": round(r["val_accuracy"], 4)} for r in record["history"]]


def validation_errors(path: str, data: Any, settings: dict[str, Any]) -> dict[str, float]:
    """Medians over the validation successes (deg): total angle to the nearest working grasp, the
    approach axis's share of it, and the labels' approach from vertical."""
    net, _ = load_checkpoint(path)
    _, val = split_scenes(len(data), settings["val_fraction"], settings["seed"])
    total, approach, tilt = [], [], []
    with torch.no_grad():
        for s in val:
            x, b = make_batch(data, np.array([s]), None, "cpu", symmetric=True)
            _, r, _ = _heads(net, x, b)
            pos = b["label"] > 0.5
            for rq, cands, acc in zip(r[pos].numpy(), b["all_quat"][pos].numpy(), b["all_accept"][pos].numpy(),
                                      strict=True):
                ok = cands[acc]
                z_pred = Rotation.from_quat(rq).apply([0.0, 0.0, 1.0])
                z_ok = Rotation.from_quat(ok).apply([0.0, 0.0, 1.0])
                total.append(np.degrees(2 * np.arccos(min(float(np.abs(ok @ rq).max()), 1.0))))
                approach.append(float(np.degrees(np.arccos(np.clip(z_ok @ z_pred, -1, 1))).min()))
                tilt.append(float(np.degrees(np.arccos(np.clip(-z_ok[0, 2], -1, 1)))))
    return {"successes": len(total), "rot_deg_median": round(float(np.median(total)), 2),
            "approach_deg_median": round(float(np.median(approach)), 2),
            "label_approach_from_vertical_deg_median": round(float(np.median(tilt)), 2),
            "labels_over_25deg_from_vertical": round(float(np.mean(np.array(tilt) > 25.0)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vgn", required=True)
    ap.add_argument("--symmetric", required=True)
    ap.add_argument("--out", default="benchmarks/results/vgn_orientation.json")
    args = ap.parse_args()
    runs = {}
    for name, path in (("vgn", args.vgn), ("symmetric", args.symmetric)):
        _, rec = load_checkpoint(path)
        if rec["settings"].get("rotation_loss", "vgn") != name:
            sys.exit(f"{path}: trained with --rotation-loss {rec['settings'].get('rotation_loss')}, not {name}")
        runs[name] = {"checkpoint": str(path), "data_dir": rec["data_dir"], "scenes": rec["scenes"],
                      "train_labels": rec["train_labels"], "train_positives": rec["train_positives"],
                      "epochs": len(rec["history"]), "best_epoch": rec["best_epoch"],
                      "wall_s": round(rec["wall_s"], 1), "settings": rec["settings"], "history": curve(rec)}
    if runs["vgn"]["data_dir"] != runs["symmetric"]["data_dir"]:
        sys.exit("the two checkpoints were trained on different data")
    common = min(runs["vgn"]["epochs"], runs["symmetric"]["epochs"])
    at = {name: r["history"][common - 1] for name, r in runs.items()}
    best = {name: r["history"][r["best_epoch"] - 1] for name, r in runs.items()}
    torch.set_num_threads(2)
    data = load(runs["vgn"]["data_dir"])
    medians = {name: validation_errors(r["checkpoint"], data, r["settings"]) for name, r in runs.items()}
    result = {"benchmark": "vgn_orientation", "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "command": "benchmarks/vgn_orientation.py " + " ".join(sys.argv[1:]),
              "at_epoch": common, "at_common_epoch": at, "at_best_epoch": best, "best_network_on_validation": medians,
              "runs": runs}
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({"at_common_epoch": at, "at_best_epoch": best, "best_network_on_validation": medians}, indent=2))


if __name__ == "__main__":
    main()
