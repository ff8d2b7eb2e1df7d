"""The ``mushroom-harvest`` command.

Subcommands live beside the stage they drive and are registered here; every user-facing error
is a ``ConfigError`` printed as one line with a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from .config import ConfigError, describe, load_config, save_config


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def cli() -> None:
    """Robotic button-mushroom harvesting: Real2Sim2Real with MPPI uprooting planning."""


# ----------------------------------------------------------------------------- config

@cli.group("config")
def config_group() -> None:
    """Show, check or write the configuration (paper Tables I-IV)."""


@config_group.command("show")
def config_show() -> None:
    """Every parameter with its default, allowed range and meaning."""
    click.echo(describe())


@config_group.command("check")
@click.argument("path", type=click.Path(dir_okay=False))
def config_check(path: str) -> None:
    """Validate a configuration file."""
    load_config(path)
    click.echo(f"{path}: ok")


@config_group.command("write")
@click.argument("path", type=click.Path(dir_okay=False))
def config_write(path: str) -> None:
    """Write the default configuration to PATH (YAML)."""
    from .config import Config

    save_config(Config(), path)
    click.echo(f"wrote {path}")


# ----------------------------------------------------------------------------- scene

@cli.group("scene")
def scene_group() -> None:
    """Create and check bed files."""


@scene_group.command("generate")
@click.option("--n", "n", type=int, default=8, show_default=True, help="number of harvest-size mushrooms")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--size", type=(float, float), default=(0.30, 0.30), show_default=True, help="bed size (m)")
@click.option("--cluster-probability", type=click.FloatRange(0, 1), default=0.4, show_default=True,
              help="chance that a mushroom grows touching an earlier one")
@click.option("--casing", type=click.Choice(["flat", "rough"]), default="flat", show_default=True,
              help="flat casing, or rough: furrows and clumps of +-1-2 cm, some caps partly sunk (docs/beds.md)")
@click.option("--pins", type=click.IntRange(0, None), default=0, show_default=True,
              help="pins and small buttons (caps 5-30 mm) among the harvest-size caps")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="bed file (.yaml or .json)")
def scene_generate(n: int, seed: int, size: tuple[float, float], cluster_probability: float, casing: str,
                   pins: int, out: str) -> None:
    """A seeded, realistic bed of harvest-size mushrooms (and pins, on a flat or rough casing)."""
    from .scene import generate_bed

    scene = generate_bed(n, seed, size=size, cluster_probability=cluster_probability, casing=casing, pins=pins)
    scene.save(out)
    extra = (f" and {pins} pins" if pins else "") + (" (rough casing)" if casing == "rough" else "")
    click.echo(f"wrote {out}: {n} mushrooms on a {size[0]} x {size[1]} m bed{extra}")


@scene_group.command("check")
@click.argument("path", type=click.Path(dir_okay=False))
def scene_check(path: str) -> None:
    """Validate a bed file (on a rough casing: each mushroom on the surface, its cap clear of it)."""
    from .scene import load_scene

    scene = load_scene(path)
    note = ""
    if not scene.bed.casing.is_flat:
        lo, hi = scene.bed.surface.grid().z_range
        note = f", rough casing {lo * 1e3:+.1f} to {hi * 1e3:+.1f} mm"
    click.echo(f"{path}: ok, {len(scene.mushrooms)} mushrooms{note}")


# ----------------------------------------------------------------------------- simulation

def _sim_options(f: Callable[..., Any]) -> Callable[..., Any]:
    f = click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                     help="configuration file (YAML); defaults: paper Tables I-IV")(f)
    f = click.option("--scene", "scene_path", type=click.Path(dir_okay=False), default=None,
                     help="bed file; default: one harvest-size mushroom")(f)
    f = click.option("--target", type=int, default=None, help="id of the mushroom to grip (default: nearest "
                                                             "the bed centre)")(f)
    f = click.option("--friction", type=float, default=None, help="override the cap friction c_c")(f)
    return f


@cli.command("sim")
@_sim_options
@click.option("--video", type=click.Path(dir_okay=False), default="sim.mp4", show_default=True,
              help="video file (.mp4 or .gif)")
@click.option("--plot", type=click.Path(dir_okay=False), default=None,
              help="also write a plot of stress, grip force and tilt (.png)")
def sim_cmd(config_path: str | None, scene_path: str | None, target: int | None, friction: float | None,
            video: str, plot: str | None) -> None:
    """A scripted interaction, rendered headless: the gripper closes on a cap, pulls, bends."""
    from .sim.demo import run_scripted_demo

    result = run_scripted_demo(config_path, scene_path, target, friction, video, plot)
    if video:
        from .report.video import write_video

        write_video(video, result.frames, fps=result.fps)
    if plot:
        from .report.plots import plot_demo

        plot_demo(result, Path(plot))
    click.echo(result.summary())


@cli.command("demo")
@click.option("--out", type=click.Path(file_okay=False), default="runs/demo", show_default=True)
@click.option("--samples", type=click.IntRange(1, 100000), default=None, help="MPPI samples (default 60, Table III)")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--video/--no-video", default=True, show_default=True)
@click.option("--engine", type=click.Choice(["mujoco", "pybullet"]), default=None,
              help="physics engine of the planner (default: config mppi.engine)")
@click.option("--rerun/--no-rerun", "rerun", default=True, show_default=True,
              help="write OUT/harvest.rrd, a Rerun recording of the run")
def demo_cmd(out: str, samples: int | None, seed: int, video: bool, engine: str | None, rerun: bool) -> None:
    """The main job: the whole harvesting loop (Algorithm 1) on the bed shipped with the package.
    Writes OUT/summary.json, OUT/report.html (every pick: scan, detections, grasp, plan, outcome),
    OUT/harvest.mp4 (the real-world run) and OUT/harvest.rrd (the run in 3D, for the Rerun viewer)."""
    from .evaluate import demo_scene, run_harvest
    from .harvest_commands import configured, echo_summary, note_stop_hint

    cfg = configured(None, samples, None, engine)
    note_stop_hint(out, True)
    summary = run_harvest(demo_scene(), cfg, Path(out), seed, video, None, label="demo",
                          rerun=Path(out) / "harvest.rrd" if rerun else None)
    echo_summary(summary, out)


from .planning.commands import abtest_cmd, plan_cmd  # noqa: E402
from .planning.uproot import WorkerError  # noqa: E402
from .sysid.commands import sysid_cmd  # noqa: E402

cli.add_command(sysid_cmd)
cli.add_command(plan_cmd)
cli.add_command(abtest_cmd)

from .perception.commands import scan_cmd  # noqa: E402

cli.add_command(scan_cmd)

from .grasping.commands import grasp_cmd, grasp_data_cmd, grasp_eval_cmd, train_vgn_cmd  # noqa: E402

cli.add_command(grasp_cmd)
cli.add_command(grasp_eval_cmd)
cli.add_command(grasp_data_cmd)
cli.add_command(train_vgn_cmd)

from .harvest_commands import eval_cmd, harvest_cmd, redo_pick_cmd  # noqa: E402

cli.add_command(harvest_cmd)
cli.add_command(eval_cmd)
cli.add_command(redo_pick_cmd)

from .perception.detect import detect_cmd  # noqa: E402

cli.add_command(detect_cmd)


# ----------------------------------------------------------------------------- every command

def _with_settings_and_record(cmd: click.Command) -> None:
    """Give ``cmd`` a repeatable ``--set section.key=value`` (validated as the YAML is, applied on top
    of ``--config`` by every ``load_config`` of the run) and, where it writes into an ``--out`` run
    folder (or resumes a ``--resume`` one), a ``run.json`` there (``provenance``) however the run ends."""
    import functools
    import time

    from . import provenance
    from .config import settings

    cmd.params.append(click.Option(["--set", "sets"], multiple=True, metavar="SECTION.KEY=VALUE",
                                   help="override one configuration value (repeatable), e.g. --set mppi.samples=30"))
    outs = [p for p in cmd.params if p.name in ("out", "resume_dir") and isinstance(p.type, click.Path)
            and not p.type.file_okay]   # run folders (not a single output file: a bed, a checkpoint)
    callback = cmd.callback
    assert callback is not None

    @functools.wraps(callback)
    def run(*args: Any, sets: tuple[str, ...] = (), **kwargs: Any) -> Any:
        from .harvest_commands import STOP_HINT

        STOP_HINT.clear()
        t0, status = time.perf_counter(), "failed"
        with settings(sets):
            provenance.forget_config()
            try:
                out = callback(*args, **kwargs)
                status = "completed"
                return out
            except (KeyboardInterrupt, click.exceptions.Abort):
                status = "stopped"
                raise
            finally:
                target = next(((p, kwargs[p.name]) for p in outs if kwargs.get(p.name)), None)
                # a run that failed before it wrote anything (bad input) leaves no folder behind
                if target is not None and (status != "failed" or Path(target[1]).exists()):
                    _, where = target
                    try:
                        try:
                            cfg = provenance.noted_config() or load_config(kwargs.get("config_path"))
                        except ConfigError:   # the run failed on its configuration: record it without one
                            cfg = None
                        options = {**kwargs, "set": list(sets)}
                        record = provenance.run_record(cfg, options, time.perf_counter() - t0, status)
                        provenance.write_run_json(Path(where) / provenance.RUN_FILE, record)
                    except Exception as exc:   # the run's own outcome (and its exit code) comes first
                        click.echo(f"warning: {where}/run.json not written ({exc})", err=True)

    cmd.callback = run


def _every_command(group: click.Group) -> list[click.Command]:
    out: list[click.Command] = []
    for sub in group.commands.values():
        out += _every_command(sub) if isinstance(sub, click.Group) else [sub]
    return out


for _cmd in _every_command(cli):
    _with_settings_and_record(_cmd)


_STOPPED_BY: list[int] = []


def _stop(signum: int, _frame: Any) -> None:
    """SIGTERM (what a process manager sends) stops a run as Ctrl-C does."""
    _STOPPED_BY.append(signum)
    signal.signal(signum, signal.SIG_IGN)   # once is enough: the run is already stopping
    raise KeyboardInterrupt


def main() -> None:
    """Entry point: one clear line and exit code 2 for any malformed input; Ctrl-C and SIGTERM stop
    a run with one line (and exit code 128 + the signal's number), its records kept."""
    from .harvest_commands import STOP_HINT

    signal.signal(signal.SIGTERM, _stop)
    try:
        cli.main(standalone_mode=False)
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except WorkerError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except (click.exceptions.Abort, KeyboardInterrupt):
        signum = _STOPPED_BY[0] if _STOPPED_BY else int(signal.SIGINT)
        click.echo(f"stopped by {signal.Signals(signum).name}" + (f": {STOP_HINT[0]}" if STOP_HINT else ""),
                   err=True)
        sys.exit(128 + signum)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
