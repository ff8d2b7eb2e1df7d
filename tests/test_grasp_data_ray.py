"""Grasp data on Ray (issue 16): ``grasp-data --ray`` runs one Ray task per scene on a local Ray
cluster of 2 CPUs and writes the same scene files as a run in this process, and resumes."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mushroom_harvest.cli import cli
from mushroom_harvest.config import ConfigError
from mushroom_harvest.grasping.data import DataRecipe, generate

RECIPE = DataRecipe(scenes=2, points=3, yaws=2, max_mushrooms=3, views=3)


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[None]:
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def _same_files(a: Path, b: Path) -> None:
    names = sorted(p.name for p in a.glob("scene_*.npz"))
    assert names == sorted(p.name for p in b.glob("scene_*.npz")) and names
    for name in names:
        with np.load(a / name) as x, np.load(b / name) as y:
            assert sorted(x.files) == sorted(y.files)
            for key in x.files:
                assert np.array_equal(x[key], y[key]), (name, key)


@pytest.mark.slow
def test_ray_tasks_write_the_same_files_as_a_local_run_and_resume(tmp_path: Path, ray_cluster: None) -> None:
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    generate(local, RECIPE, seed=3)
    lines: list[str] = []
    r = generate(on_ray, RECIPE, seed=3, ray="auto", progress=lines.append)
    assert r["generated"] == 2 and r["trials"] == 2 * RECIPE.points * RECIPE.yaws
    assert len(lines) == 2 and all("trials/s" in line and "left" in line for line in lines)
    _same_files(local, on_ray)
    (on_ray / "scene_00001.npz").unlink()
    again = generate(on_ray, RECIPE, seed=3, ray="auto")
    assert (again["generated"], again["skipped"]) == (1, 1)
    _same_files(local, on_ray)


def test_grasp_data_command_checks_ray_and_trial_step(tmp_path: Path) -> None:
    runner = CliRunner()
    for args, words in ((["--ray", "nonsense"], "--ray"), (["--trial-dt", "0.003"], "--trial-dt")):
        res = runner.invoke(cli, ["grasp-data", "--out", str(tmp_path / "d"), "--scenes", "1", *args])
        # a ConfigError is what ``cli.main`` turns into one line and exit code 2 (test_cli.py)
        assert isinstance(res.exception, ConfigError), res.output
        assert words in str(res.exception)


def test_a_tasks_own_error_comes_back_as_itself(ray_cluster: None) -> None:
    """A ConfigError raised inside a Ray task reaches the caller as that one-line error, not Ray's
    wrapper with the worker's traceback."""
    from mushroom_harvest.parallel import run_tasks
    from mushroom_harvest.scene import generate_bed

    with pytest.raises(ConfigError) as exc:
        list(run_tasks(generate_bed, [(-1, 0)], ray="auto"))
    assert type(exc.value) is ConfigError and "\n" not in str(exc.value)
