"""The stress-strain trial file: one CSV per trial, a commented specimen header, then samples.

The format is documented in ``sysid/__init__.py``. ``load_trial`` checks every rule there and
raises one ``ConfigError`` line naming the file, the line and the problem; ``write_trial`` writes
the same format (the synthetic generator and the shipped sample use it).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import ConfigError

MOTIONS: tuple[str, ...] = ("pull", "bend", "twist")
COLUMNS: tuple[str, ...] = ("time_s", "force_N", "torque_Nm", "displacement_m", "rotation_rad")
#: The two channels each motion needs: (load, motion). The other columns may be empty.
CHANNELS: dict[str, tuple[str, str]] = {
    "pull": ("force_N", "displacement_m"),
    "bend": ("force_N", "rotation_rad"),
    "twist": ("torque_Nm", "rotation_rad"),
}
#: Header fields every trial needs, and the ones a motion adds.
GEOMETRY_FIELDS: tuple[str, ...] = ("stem_diameter_m", "root_length_m")
EXTRA_FIELDS: dict[str, tuple[str, ...]] = {"pull": (), "bend": ("lever_height_m",), "twist": ()}
#: Geometry must be a positive length below this (m): a stem is centimetres, not metres.
MAX_LENGTH_M = 1.0
MIN_ROWS = 20


@dataclass(frozen=True)
class Trial:
    """One stress-strain trial: the specimen and its samples (SI units).

    ``load`` and ``motion`` are the two channels the motion uses (``CHANNELS``): axial force (N)
    and axial displacement (m) for a pull, side force (N) at ``lever_height_m`` and the stem's
    rotation at the root (rad) for a bend, torque about the stem axis (N m) and the twist angle
    (rad) for a twist."""

    source: str
    motion: str
    stem_diameter_m: float
    root_length_m: float
    time_s: np.ndarray
    load: np.ndarray
    displacement: np.ndarray
    lever_height_m: float | None = None
    header: dict[str, str] = field(default_factory=dict)  # every `# key: value` line, as text
    first_data_line: int = 0  # file line (1-based) of the first sample, for messages

    @property
    def is_synthetic(self) -> bool:
        return "synthetic" in self.header

    def line_of(self, index: int) -> int:
        """The file line that holds sample ``index``."""
        return self.first_data_line + index


def _fail(path: str, line: int | None, problem: str) -> ConfigError:
    at = f": line {line}" if line is not None else ""
    return ConfigError(f"{path}{at}: {problem}")


def _length(path: str, line: int, key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _fail(path, line, f"{key} = {text!r}: not a number") from None
    if not math.isfinite(value) or value <= 0.0:
        raise _fail(path, line, f"{key} = {text}: must be a positive length in metres")
    if value > MAX_LENGTH_M:
        raise _fail(path, line, f"{key} = {text}: a stem length over {MAX_LENGTH_M} m is not plausible "
                                "(units are metres)")
    return value


def _parse_header(path: str, lines: Sequence[str]) -> tuple[dict[str, str], dict[str, int], int]:
    """The `# key: value` lines at the top: values, their line numbers, and the index of the
    first non-comment line."""
    header: dict[str, str] = {}
    where: dict[str, int] = {}
    i = 0
    while i < len(lines) and (lines[i].lstrip().startswith("#") or not lines[i].strip()):
        text = lines[i].lstrip()[1:].strip() if lines[i].strip() else ""
        if ":" in text:
            key, value = (part.strip() for part in text.split(":", 1))
            if key and " " not in key:
                if key in header:
                    raise _fail(path, i + 1, f"header field '{key}' given twice (first on line {where[key]})")
                header[key], where[key] = value, i + 1
        i += 1
    return header, where, i


def load_trial(path: str | Path) -> Trial:
    """Read and validate one trial file (format: ``sysid/__init__.py``)."""
    name = str(path)
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{name}: not a text file") from None
    header, where, start = _parse_header(name, lines)

    if "motion" not in header:
        raise _fail(name, None, "header field 'motion' missing (want a line '# motion: pull|bend|twist')")
    motion = header["motion"].lower()
    if motion not in MOTIONS:
        raise _fail(name, where["motion"], f"motion = {header['motion']!r}: unknown, must be one of "
                                           f"{', '.join(MOTIONS)}")
    geometry: dict[str, float] = {}
    for key in GEOMETRY_FIELDS + EXTRA_FIELDS[motion]:
        if key not in header:
            raise _fail(name, None, f"header field '{key}' missing (want a line '# {key}: <metres>' "
                                    f"for a {motion} trial)")
        geometry[key] = _length(name, where[key], key, header[key])

    if start >= len(lines):
        raise _fail(name, None, "no column line after the header (want " + ",".join(COLUMNS) + ")")
    columns = [c.strip() for c in next(csv.reader([lines[start]]))]
    col_line = start + 1
    for col in COLUMNS:
        if col not in columns:
            raise _fail(name, col_line, f"column '{col}' missing (the columns must include "
                                        f"{','.join(COLUMNS)}; one that does not apply may be left empty)")
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes:
        raise _fail(name, col_line, f"column '{dupes[0]}' given twice")
    load_col, motion_col = CHANNELS[motion]
    idx = {c: columns.index(c) for c in ("time_s", load_col, motion_col)}

    data: dict[str, list[float]] = {c: [] for c in idx}
    first_data_line = col_line + 1
    for number, row in enumerate(csv.reader(lines[start + 1:]), start=first_data_line):
        if not row or all(not cell.strip() for cell in row):
            continue  # blank line
        if row[0].lstrip().startswith("#"):
            raise _fail(name, number, "comment line among the samples (comments belong in the header)")
        if len(row) != len(columns):
            raise _fail(name, number, f"{len(row)} fields, the column line has {len(columns)}")
        for col, j in idx.items():
            text = row[j].strip()
            if not text:
                raise _fail(name, number, f"{col} is empty (a {motion} trial needs {col} in every row)")
            try:
                value = float(text)
            except ValueError:
                raise _fail(name, number, f"{col} = {text!r}: not a number") from None
            if math.isnan(value):
                raise _fail(name, number, f"{col} is NaN")
            if math.isinf(value):
                raise _fail(name, number, f"{col} = {text}: not finite")
            data[col].append(value)
        t = data["time_s"]
        if len(t) > 1 and t[-1] <= t[-2]:
            raise _fail(name, number, f"time_s = {t[-1]:g} is not after the previous row's {t[-2]:g} "
                                      "(time must increase)")
    if len(data["time_s"]) < MIN_ROWS:
        raise _fail(name, None, f"{len(data['time_s'])} samples, need at least {MIN_ROWS}")
    return Trial(source=name, motion=motion, stem_diameter_m=geometry["stem_diameter_m"],
                 root_length_m=geometry["root_length_m"], lever_height_m=geometry.get("lever_height_m"),
                 time_s=np.asarray(data["time_s"]), load=np.asarray(data[load_col]),
                 displacement=np.asarray(data[motion_col]), header=header, first_data_line=first_data_line)


def find_trial_files(paths: Iterable[str | Path]) -> list[Path]:
    """The CSV files named, with every ``*.csv`` inside a named folder (sorted)."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.csv"))
            if not found:
                raise ConfigError(f"{p}: folder holds no .csv trial files")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise ConfigError(f"{p}: no such file or folder")
    return files


def load_trials(paths: Iterable[str | Path]) -> list[Trial]:
    return [load_trial(f) for f in find_trial_files(paths)]


def write_trial(trial: Trial, path: str | Path, notes: Sequence[str] = ()) -> None:
    """Write ``trial`` in the trial format; ``notes`` become free comment lines at the top."""
    out = [f"# {n}" for n in notes]
    out += [f"# {k}: {v}" for k, v in trial.header.items() if k not in
            ("motion", "stem_diameter_m", "root_length_m", "lever_height_m")]
    out += [f"# motion: {trial.motion}", f"# stem_diameter_m: {trial.stem_diameter_m:.5g}",
            f"# root_length_m: {trial.root_length_m:.5g}"]
    if trial.motion == "bend":
        out.append(f"# lever_height_m: {trial.lever_height_m:.5g}")
    out.append(",".join(COLUMNS))
    load_col, motion_col = CHANNELS[trial.motion]
    for t, f, x in zip(trial.time_s, trial.load, trial.displacement, strict=True):
        cells = {"time_s": f"{t:.6f}", load_col: f"{f:.6g}", motion_col: f"{x:.6g}"}
        out.append(",".join(cells.get(c, "") for c in COLUMNS))
    Path(path).write_text("\n".join(out) + "\n")
