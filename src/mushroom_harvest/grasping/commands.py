"""``mushroom-harvest grasp``, ``grasp-eval``, ``grasp-data`` and ``train-vgn``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..config import ConfigError, load_config
from ..scene import load_scene
from . import DETECTORS, make_detector, select_target
from .grasp import Grasp
from .select import TargetSelection

WEIGHTS_HELP = ("VGN's network (--detector vgn): this project's checkpoint or VGN's own weights, e.g. "
                "ethz-asl/vgn's vgn_conv.pth (default: the shipped checkpoint; docs/grasping.md)")


def grasps_json(grasps: list[Grasp], selection: TargetSelection | None) -> dict[str, object]:
    """``{"grasps": [...], "target": {"mushroom_index": i, "grasp_index": j} or null}``."""
    target = None if selection is None else {"mushroom_index": selection.mushroom_index,
                                             "grasp_index": selection.grasp_index}
    return {"grasps": [g.to_dict() for g in grasps], "target": target}


@click.command("grasp")
@click.option("--scene", "scene_path", type=click.Path(dir_okay=False), required=True, help="bed file (.yaml/.json)")
@click.option("--detector", type=click.Choice(DETECTORS), default="analytic", show_default=True,
              help="analytic: top-down across each detected cap; vgn: the network on the TSDF")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help=WEIGHTS_HELP)
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="the same as --weights (the older name)")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the scan's noise and pose errors")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None, help="parameters (YAML)")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="output folder")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="also write a Rerun recording (.rrd): the cloud, the detections, every grasp and the chosen "
                   "target, the bed file's mushrooms")
def grasp_cmd(scene_path: str, detector: str, checkpoint: str | None, seed: int, config_path: str | None,
              out: str, rerun_path: str | None = None, weights: str | None = None) -> None:
    """Scan a bed, detect grasps and choose the target (Algorithm 1 lines 2-6).

    Writes DIR/grasps.json (ranked grasps and the target), DIR/detections.json (the perception's
    detections, which the target's mushroom_index indexes), DIR/target.json (why that target)
    and DIR/grasps.png (the grasps over the point cloud)."""
    from ..perception.perceive import scan_scene
    from .plot import plot_grasps

    if rerun_path is not None:
        from ..report.recording import check_rrd_path

        check_rrd_path(rerun_path)
    scene = load_scene(scene_path)
    cfg = load_config(config_path)
    det = make_detector(detector, checkpoint, cfg, weights=weights)
    result = scan_scene(scene, cfg.perception, seed=seed)
    grasps = det.detect(result.fusion, result.detections)
    sel = select_target(grasps, result.detections)
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    (o / "grasps.json").write_text(json.dumps(grasps_json(grasps, sel), indent=2))
    (o / "detections.json").write_text(json.dumps({"mushrooms": [d.to_dict() for d in result.detections]}, indent=2))
    (o / "target.json").write_text(json.dumps(None if sel is None else sel.to_dict(), indent=2))
    plot_grasps(result.fusion.points, result.detections, grasps, o / "grasps.png",
                None if sel is None else (sel.mushroom_index, sel.grasp_index),
                title=f"{scene_path}: {detector}, {len(grasps)} grasps")
    click.echo(f"{len(result.detections)} mushrooms detected, {len(grasps)} grasps ({detector})")
    click.echo("no grasp matches a detected mushroom" if sel is None else f"target: {sel.reason}")
    click.echo(f"wrote {out}/grasps.json, detections.json, target.json, grasps.png")
    if rerun_path is not None:
        from ..report.recording import Recording

        with Recording(rerun_path, name=f"grasp {scene_path} ({detector})") as rec:
            rec.log_scene(scene)
            rec.log_perception(result)
            rec.log_grasps(grasps, sel, result.detections)
        click.echo(f"wrote {rerun_path}")


@click.command("grasp-eval")
@click.option("--scene", "scene_paths", type=click.Path(dir_okay=False), multiple=True, required=True,
              help="bed file (.yaml/.json); repeat for more beds")
@click.option("--detector", type=click.Choice(DETECTORS), default="analytic", show_default=True,
              help="analytic: top-down across each detected cap; vgn: the network on the TSDF")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help=WEIGHTS_HELP)
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the scans' noise and pose errors")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None, help="parameters (YAML)")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="output folder")
def grasp_eval_cmd(scene_paths: tuple[str, ...], detector: str, weights: str | None, seed: int,
                   config_path: str | None, out: str) -> None:
    """Try a detector's top grasp on each bed's selected target in simulation.

    Each bed is scanned by the simulated camera, the target chosen as the harvesting loop does,
    and the top grasp on it executed on the true bed: closed at f_safe, held and lifted 5 cm
    without the squeeze exceeding f_safe. Writes DIR/grasp_eval.json: {detector, trials,
    successes, success_rate, per_bed: [{scene, target_id, success, reason}]}."""
    from .evaluate import grasp_eval

    scenes = [(path, load_scene(path)) for path in scene_paths]   # every bed checked before any work
    cfg = load_config(config_path)
    det = make_detector(detector, None, cfg, weights=weights)
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    doc = grasp_eval(scenes, det, detector, cfg, seed=seed, progress=lambda m: click.echo(m, err=True))
    (o / "grasp_eval.json").write_text(json.dumps(doc, indent=2))
    click.echo(f"{detector}: {doc['successes']} of {doc['trials']} targets grasped and lifted within f_safe")
    click.echo(f"wrote {out}/grasp_eval.json")


@click.command("grasp-data")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="data folder (resumed if present)")
@click.option("--scenes", type=int, default=300, show_default=True, help="generated beds")
@click.option("--points", type=int, default=32, show_default=True, help="surface points per bed")
@click.option("--yaws", type=int, default=6, show_default=True, help="rotations tried per point")
@click.option("--max-mushrooms", type=int, default=10, show_default=True)
@click.option("--workers", type=int, default=2, show_default=True,
              help="processes (one scene each at a time); with --ray local/auto without a cluster: its CPUs")
@click.option("--ray", "ray_address", default=None, metavar="auto|local|ADDRESS",
              help="one Ray task per scene: auto = the cluster this machine belongs to, else a private local "
                   "one; local = always the private one; ADDRESS (host:port, ray://host:port) = that cluster "
                   "(its nodes need this package installed). The files are the same as without --ray.")
@click.option("--trial-dt", type=float, default=0.002, show_default=True,
              help="physics step of the grasp trials (s); 2 ms agrees with 1 ms on 99.5% of trials "
                   "(benchmarks/grasp_trials.py)")
@click.option("--opening", type=click.Choice(["full", "cap"]), default="full", show_default=True,
              help="how far the hand opens for a trial: full (VGN's recipe), or cap (as the harvest opens it "
                   "on the nearest mushroom: its cap plus 1 cm)")
@click.option("--seed", type=int, default=0, show_default=True)
def grasp_data_cmd(out: str, scenes: int, points: int, yaws: int, max_mushrooms: int, workers: int,
                   ray_address: str | None, trial_dt: float, opening: str, seed: int) -> None:
    """Label grasps by simulated close-and-lift trials on generated beds (VGN's recipe)."""
    from ..parallel import check_ray
    from .data import DataRecipe, generate

    if workers < 1:
        raise ConfigError(f"--workers = {workers}: must be >= 1")
    check_ray(ray_address)
    cfg = load_config(None)
    n = round(cfg.sim.control_dt_s / trial_dt) if trial_dt > 0 else 0
    if n < 1 or abs(n * trial_dt - cfg.sim.control_dt_s) > 1e-9:
        raise ConfigError(f"--trial-dt = {trial_dt}: must divide the control period {cfg.sim.control_dt_s} s")
    recipe = DataRecipe(scenes=scenes, points=points, yaws=yaws, max_mushrooms=max_mushrooms, trial_dt_s=trial_dt,
                        opening=opening)
    r = generate(out, recipe, seed=seed, workers=workers, cfg=cfg, progress=click.echo, ray=ray_address)
    click.echo(f"{r['generated']} scenes ({r['trials']} trials) generated, {r['skipped']} already present, "
               f"{r['wall_s']:.0f} s")


@click.command("train-vgn")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), required=True, help="grasp data folder")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="checkpoint to write (.pt)")
@click.option("--epochs", type=int, default=40, show_default=True)
@click.option("--batch-scenes", type=int, default=4, show_default=True, help="grids per batch (all their labels)")
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--width-scale", type=float, default=1.0, show_default=True,
              help="filter counts relative to VGN's (1.0: the full 313k-parameter network)")
@click.option("--val-fraction", type=float, default=0.1, show_default=True)
@click.option("--augment/--no-augment", default=True, show_default=True, help="random 90-deg rotations about z")
@click.option("--free-negatives", type=int, default=32, show_default=True,
              help="free-space failures added per grid (0: VGN's labels only)")
@click.option("--rotation-loss", type=click.Choice(["symmetric", "vgn"]), default="symmetric", show_default=True,
              help="symmetric: the orientation error to the nearest yaw that worked (a round cap has many); "
                   "vgn: to the label and its pi twin only")
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda[:N]")
@click.option("--threads", type=int, default=0, show_default=True, help="torch CPU threads (0: torch's default)")
@click.option("--seed", type=int, default=0, show_default=True)
def train_vgn_cmd(data_dir: str, out: str, epochs: int, batch_scenes: int, lr: float, width_scale: float,
                  val_fraction: float, augment: bool, free_negatives: int, rotation_loss: str, device: str,
                  threads: int, seed: int) -> None:
    """Train VGN on grasp data; the checkpoint keeps the best validation epoch."""
    from .train import TrainSettings, train

    s = TrainSettings(epochs=epochs, batch_scenes=batch_scenes, lr=lr, val_fraction=val_fraction,
                      width_scale=width_scale, augment=augment, seed=seed, device=device, threads=threads,
                      free_negatives=free_negatives, rotation_loss=rotation_loss)
    r = train(data_dir, out, s, progress=click.echo)
    last = r["history"][r["best_epoch"] - 1]
    click.echo(f"wrote {out}: {r['parameters']} parameters, {r['train_labels']} training labels "
               f"({r['train_positives']} successes) from {r['train_scenes']} scenes, best epoch {r['best_epoch']} "
               f"(val loss {last.get('val_loss', float('nan')):.4f}), {r['wall_s']:.0f} s")
