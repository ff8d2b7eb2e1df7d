"""How a run was made: ``run.json`` in every run folder.

The command line, the resolved configuration (every section, perception included, after the file
and the ``--set`` overrides), the command's options (seeds, engine, counts), the versions of
Python and of the packages the results depend on, the git commit (and whether the checkout had
uncommitted changes) when the package runs from a checkout, and the wall time. A folder that
already holds a ``run.json`` (a resumed harvest) keeps the earlier records under ``previous``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from .config import Config
from .files import write_atomic

RUN_FILE = "run.json"
PACKAGES = ("mushroom-harvest", "numpy", "scipy", "pybullet", "mujoco", "open3d", "ompl", "torch", "rosbags",
            "click", "pyyaml", "matplotlib")

_NOTED: list[Config] = []   # the configuration the running command resolved last (``note_config``)


def note_config(cfg: Config) -> Config:
    """Record ``cfg`` as the running command's resolved configuration (and return it)."""
    _NOTED[:] = [cfg]
    return cfg


def noted_config() -> Config | None:
    return _NOTED[0] if _NOTED else None


def forget_config() -> None:
    _NOTED.clear()


def versions() -> dict[str, str | None]:
    """Python's and each result-relevant package's installed version (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state(path: Path | None = None) -> dict[str, Any] | None:
    """The commit of the checkout the package runs from, and whether it had uncommitted changes;
    None when it is not a git checkout (an installed wheel) or git is not there."""
    here = Path(__file__).resolve().parent if path is None else path

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "uncommitted_changes": dirty}


def run_record(cfg: Config | None, options: dict[str, Any] | None = None, wall_s: float | None = None,
               status: str = "completed", argv: list[str] | None = None,
               started: float | None = None) -> dict[str, Any]:
    """One run's provenance (module docstring); ``started``: its start (``time.time()``; default:
    ``wall_s`` before now)."""
    if started is None:
        started = time.time() - (wall_s or 0.0)
    return {
        "command": list(sys.argv if argv is None else argv),
        "status": status,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
        "wall_s": None if wall_s is None else round(wall_s, 3),
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in (options or {}).items()},
        "config": None if cfg is None else cfg.to_dict(),
        "engine": None if cfg is None else cfg.mppi.engine,
        "versions": versions(),
        "git": git_state(),
        "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
    }


def write_run_json(path: str | Path, record: dict[str, Any]) -> Path:
    """``path`` (a run folder's ``run.json``, atomically); an earlier record there moves under ``previous``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        old = None
    if isinstance(old, dict):
        record = {**record, "previous": [*old.pop("previous", []), old]}
    return write_atomic(path, json.dumps(record, indent=2, default=str))
