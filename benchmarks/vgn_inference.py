"""VGN's forward pass on one 40^3 grid on this CPU: the three heads as three convolutions (VGN's
``ConvNet.forward``, the baseline) against ``VgnNet.forward``'s one fused 6-channel head, in the
same run, and the whole ``VgnDetector.detect`` (JSON out).

    .venv/bin/python benchmarks/vgn_inference.py [--threads 2] [--n 30] [--data DIR]
        [--out benchmarks/results/vgn_inference.json]

Grids: the first ``--n`` scenes of a grasp data folder (``--data``), else scans of generated
beds. Each variant runs interleaved with the other (grid by grid, after a warm-up), so that a
noisy neighbour on a shared machine slows both alike; reported are medians, fastest and the ratio
of the medians. The outputs of the two are checked equal (max abs difference).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as fn

from mushroom_harvest.grasping.network import VgnNet
from mushroom_harvest.grasping.vgn import SHIPPED_CHECKPOINT, VgnDetector


def three_heads(net: VgnNet, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """VGN's forward: the features, then the quality, rotation and width convolutions one by one."""
    f = net.features(x)
    return torch.sigmoid(net.qual(f))[:, 0], fn.normalize(net.rot(f), dim=1), net.width(f)[:, 0]


def grids_from(data: str | None, n: int) -> tuple[list[np.ndarray], list]:
    if data:
        files = sorted(Path(data).glob("scene_*.npz"))[:n]
        return [np.load(f)["grid"].astype(np.float32) for f in files], []
    from mushroom_harvest.perception.perceive import scan_scene
    from mushroom_harvest.scene import generate_bed

    scans = [scan_scene(generate_bed(int(k % 9) + 1, seed=70_000 + k), seed=k) for k in range(n)]
    return [s.fusion.vgn.grid.astype(np.float32) for s in scans], scans


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--data", default=None)
    ap.add_argument("--detect", type=int, default=10, help="beds scanned for the whole detect call")
    ap.add_argument("--out", default="benchmarks/results/vgn_inference.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    det = VgnDetector.from_checkpoint(SHIPPED_CHECKPOINT)
    net = det.net.eval()
    grids, _ = grids_from(args.data, args.n)
    times: dict[str, list[float]] = {"three_heads": [], "fused": []}
    diff = 0.0
    with torch.no_grad():
        x0 = torch.from_numpy(grids[0])[None, None]
        three_heads(net, x0), net(x0)   # warm-up
        for g in grids:
            x = torch.from_numpy(g)[None, None]
            t0 = time.perf_counter()
            a = three_heads(net, x)
            t1 = time.perf_counter()
            b = net(x)
            t2 = time.perf_counter()
            times["three_heads"].append(t1 - t0)
            times["fused"].append(t2 - t1)
            diff = max(diff, *(float((p - q).abs().max()) for p, q in zip(a, b, strict=True)))
    _, scans = grids_from(None, args.detect)
    detect = []
    for s in scans:
        t0 = time.perf_counter()
        det.detect(s.fusion, s.detections)
        detect.append(time.perf_counter() - t0)

    def stat(v: list[float]) -> dict[str, float]:
        return {"median_ms": round(1e3 * float(np.median(v)), 2), "min_ms": round(1e3 * float(np.min(v)), 2)}

    result = {
        "benchmark": "vgn_inference", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "cpus": os.cpu_count(), "torch": torch.__version__, "threads": args.threads, "grids": len(grids),
        "grid_source": f"grasp data {Path(args.data).name}" if args.data else "scans of generated beds",
        "forward": {k: stat(v) for k, v in times.items()},
        "speedup_median": round(float(np.median(times["three_heads"]) / np.median(times["fused"])), 2),
        "max_abs_difference": diff, "detect": stat(detect), "detect_beds": len(detect),
        "target_ms": 100.0, "command": "benchmarks/vgn_inference.py " + " ".join(sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
