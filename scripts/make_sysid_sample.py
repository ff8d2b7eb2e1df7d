"""Write the shipped sample data set ``src/mushroom_harvest/data/sysid_sample`` (synthetic).

Three trials per motion from ``mushroom_harvest.sysid.synthetic`` with fixed seeds, on random
harvest-size specimens (stems 12-18 mm, roots 8-12 mm, bending levers 30-40 mm), around the
measured values (README, "Parameters and why": E 0.5 MPa, nu 0.3, anisotropy 0.2, S_y 8 kPa) with 5 %
biological variation between specimens, sensor noise 1 % and drift 0.5 % of each channel's peak,
sampled at 500 Hz. Every file's header says it is synthetic and gives its specimen's truth.

    .venv/bin/python scripts/make_sysid_sample.py [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mushroom_harvest.sysid.reader import write_trial
from mushroom_harvest.sysid.synthetic import Material, Sensors, synthetic_campaign

SEED = 2024
TRIALS_PER_MOTION = 3
SPECIMEN_CV = 0.05
SENSORS = Sensors(noise=0.01, drift=0.005, offset=0.05, sample_rate_Hz=500.0)
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "src" / "mushroom_harvest" / "data" / "sysid_sample"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("*.csv"):
        old.unlink()
    trials = synthetic_campaign(SEED, TRIALS_PER_MOTION, Material(), SENSORS, specimen_cv=SPECIMEN_CV)
    counts: dict[str, int] = {}
    for trial in trials:
        counts[trial.motion] = counts.get(trial.motion, 0) + 1
        path = args.out / f"{trial.motion}_{counts[trial.motion]:02d}.csv"
        write_trial(trial, path, notes=[
            "SYNTHETIC trial, not a measurement: made by scripts/make_sysid_sample.py "
            f"(campaign seed {SEED}) with mushroom_harvest.sysid.synthetic",
        ])
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
