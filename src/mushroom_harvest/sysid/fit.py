"""Fitting the root's moduli and failure stress from stress-strain trials (paper Fig. 4).

Every rule used here (tare, failure point, near-linear region, slope correction, combination of
trials) is stated in the documentation of ``sysid/__init__.py``; the constants below are those
rules' numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats
from scipy.ndimage import uniform_filter1d
from scipy.signal import savgol_coeffs, savgol_filter

from ..config import ConfigError
from ..mushroom.model import RootSection
from .reader import MOTIONS, Trial

# --- rule constants (documented in sysid/__init__.py)
REST_LEVEL = 0.05        # the rest segment ends where the load first leaves +-5 % of its peak
REST_SMOOTH = 11         # ... judged on an 11-sample moving average
REST_KEEP = 0.8          # ... of which the first 80 % is used (the onset of loading excluded)
MIN_REST_SAMPLES = 10    # fewer rest samples cannot give the offsets a sd to judge noise by
DROP_LEVEL = 0.5         # the root has failed once the load falls below half its peak
FAIL_WINDOW = 0.05       # the failure stress: quadratic in time over the last 5 % of the loading
MIN_FAIL_SAMPLES = 10    # a quadratic through fewer points near failure is noise, not a trend
FAIL_OUTLIER_SD = 4.0    # a last sample this many sd below that quadratic belongs to the drop
STRAIN_SMOOTH_S = 0.05   # the strain is smoothed along time (Savitzky-Golay, 2nd order, 50 ms)
LEVEL_STEP = 0.05        # candidate windows start and end on multiples of 5 % of the failure stress
LEVEL_LO, LEVEL_HI = 0.05, 0.95  # ... between 5 % (above the rest noise) and 95 % (before the yield knee)
MIN_WIDTH = 0.20         # ... and span at least 20 % of it
MIN_WINDOW_SAMPLES = 20  # a slope and its uncertainty from fewer samples are not worth reporting
CURVATURE_P = 0.01       # a window is near-linear if a cubic is not significantly better (p > 0.01)
TANGENT_TOL = 0.02       # ... or the cubic's tangent stays within 2 % of the line's slope
MODE_SPREAD_WARN = 0.25  # warn if a motion's failure stress is > 25 % from the pooled S_y
MEDIAN_SE = math.sqrt(math.pi / 2.0)  # standard error of a median = 1.2533 sd / sqrt(n) (normal data)

STRESS_NAME = {"pull": "sigma = N / A", "bend": "sigma = M c / I", "twist": "tau = T r / J"}
STRAIN_NAME = {"pull": "epsilon = delta / L", "bend": "epsilon = theta c / L", "twist": "gamma = phi r / L"}
MODULUS_NAME = {"pull": "E", "bend": "E_b", "twist": "G"}


def stress_strain(trial: Trial) -> tuple[np.ndarray, np.ndarray]:
    """The trial's stress (Pa) and strain from its load and motion channels.

    pull: sigma = N / A, epsilon = delta / L; bend: sigma = M c / I with M = F h, epsilon =
    theta c / L; twist: tau = T r / J, gamma = phi r / L (r = c = d / 2)."""
    sec = RootSection(trial.stem_diameter_m)
    c, L = sec.fibre_m, trial.root_length_m
    if trial.motion == "pull":
        return trial.load / sec.area_m2, trial.displacement / L
    if trial.motion == "bend":
        assert trial.lever_height_m is not None
        return trial.load * trial.lever_height_m * c / sec.second_moment_m4, trial.displacement * c / L
    return trial.load * c / sec.polar_moment_m4, trial.displacement * c / L


@dataclass(frozen=True)
class LineFit:
    """Least-squares line over the near-linear region of one trial."""

    slope: float         # the modulus, Pa, after the strain-noise correction
    slope_se: float      # its standard error, Pa
    intercept: float     # Pa
    r2: float
    start: int           # sample indices [start, stop)
    stop: int
    level_lo: float      # the window as fractions of the failure stress
    level_hi: float
    attenuation: float   # the reliability ratio the raw slope was divided by (1: no correction)
    linear_test: str     # why the window passed: "F-test", "tangent", or "fallback"


@dataclass(frozen=True)
class TrialFit:
    """Everything fitted on one trial."""

    trial: Trial
    stress_Pa: np.ndarray      # tared, loading direction positive
    strain: np.ndarray
    line: LineFit
    failure_index: int
    failure_stress_Pa: float   # in the motion's own measure (sigma or tau)
    failure_strain: float
    rest_samples: int
    notes: tuple[str, ...] = ()

    @property
    def motion(self) -> str:
        return self.trial.motion

    @property
    def modulus_Pa(self) -> float:
        return self.line.slope

    @property
    def von_mises_at_failure_Pa(self) -> float:
        """Eq. 2 with the one component the motion loads: sigma for pull and bend, sqrt(3) tau twist."""
        return self.failure_stress_Pa * (math.sqrt(3.0) if self.motion == "twist" else 1.0)

    @property
    def stiffness(self) -> float:
        """The specimen's measured stiffness: K_pull = E A / L (N/m), K_bend = E_b I / L and
        K_rot = G J / L (N m/rad)."""
        sec = RootSection(self.trial.stem_diameter_m)
        geo = {"pull": sec.area_m2, "bend": sec.second_moment_m4, "twist": sec.polar_moment_m4}[self.motion]
        return self.modulus_Pa * geo / self.trial.root_length_m


@dataclass(frozen=True)
class Estimate:
    """A combined value: the median over trials with its standard error."""

    value: float
    se: float
    values: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.values)


@dataclass(frozen=True)
class SysIdResult:
    """The identified mushroom parameters (measured scale, before kinodynamic scaling)."""

    fits: tuple[TrialFit, ...]
    young_modulus: Estimate           # E from the pulls
    shear_modulus: Estimate           # G from the twists
    bending_modulus: Estimate         # E_b from the bends
    poisson_raw: float                # E / (2 G) - 1 before the physical-range check
    poisson_ratio: float              # in [0, 0.5]
    poisson_se: float
    bend_anisotropy: Estimate
    yield_stress: Estimate            # pooled over all trials
    yield_by_motion: dict[str, float]
    root_length_m: float              # median specimen root length
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def by_motion(self, motion: str) -> list[TrialFit]:
        return [f for f in self.fits if f.motion == motion]


# ----------------------------------------------------------------------------- one trial

def _err(trial: Trial, index: int | None, problem: str) -> ConfigError:
    at = f": line {trial.line_of(index)}" if index is not None and trial.first_data_line else ""
    return ConfigError(f"{trial.source}{at}: {problem}")


def _rest(load: np.ndarray) -> int:
    """Number of samples of the rest segment before loading (0 if none)."""
    n0 = max(3, min(10, len(load) // 10))
    smooth = uniform_filter1d(load, size=REST_SMOOTH, mode="nearest")
    base = float(np.median(smooth[:n0]))
    dev = np.abs(smooth - base)
    peak = float(np.max(dev))
    if peak <= 0.0:
        return 0
    leave = int(np.argmax(dev > REST_LEVEL * peak))
    keep = int(REST_KEEP * leave)
    return keep if keep >= MIN_REST_SAMPLES else 0


def _detrended_sd(x: np.ndarray) -> float:
    t = np.arange(len(x), dtype=float)
    coef = np.polyfit(t, x, 1)
    return float(np.std(x - np.polyval(coef, t), ddof=2))


def _failure(trial: Trial, t: np.ndarray, y: np.ndarray, x: np.ndarray, noise_sd: float | None
             ) -> tuple[int, float, float, list[str]]:
    """Failure index, stress and strain: the load's peak before it falls below half of it."""
    notes: list[str] = []
    i_max = int(np.argmax(y))
    peak = float(y[i_max])
    if peak <= 0.0:
        raise _err(trial, None, "the load never rises above its starting value (no loading in this trial)")
    below = np.nonzero(y[i_max + 1:] < DROP_LEVEL * peak)[0]
    if len(below) == 0:
        raise _err(trial, i_max, "no failure: the load peaks here and never falls below half the peak "
                                 "afterwards (each trial must run until the root fails)")
    end = i_max + 1 + int(below[0]) - 1  # last sample before the drop
    n_load = end + 1
    k = max(MIN_FAIL_SAMPLES, int(FAIL_WINDOW * n_load))
    if n_load < 2 * k:
        raise _err(trial, end, f"only {n_load} samples before the failure; too few to fit")
    for _ in range(5):
        sl = slice(end - k + 1, end + 1)
        tc = t[sl] - t[end]
        coef = np.polyfit(tc, y[sl], 2)
        res = y[sl] - np.polyval(coef, tc)
        sd = noise_sd if noise_sd else float(np.std(res, ddof=3))
        if res[-1] < -FAIL_OUTLIER_SD * sd:
            end -= 1  # a sample already on the way down
            continue
        break
    stress_f = float(coef[-1])
    xcoef = np.polyfit(tc, x[sl], 1)
    strain_f = float(xcoef[-1])
    if stress_f < 0.5 * peak:
        notes.append("failure point uncertain (the load near the peak is erratic)")
    return end, stress_f, strain_f, notes


def _ols(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float, float]:
    """slope, intercept, slope standard error, R^2, residual sum of squares."""
    xm, ym = x.mean(), y.mean()
    sxx = float(np.sum((x - xm) ** 2))
    slope = float(np.sum((x - xm) * (y - ym)) / sxx)
    intercept = float(ym - slope * xm)
    rss = float(np.sum((y - intercept - slope * x) ** 2))
    syy = float(np.sum((y - ym) ** 2))
    se = math.sqrt(rss / (len(x) - 2) / sxx)
    return slope, intercept, se, 1.0 - rss / syy if syy > 0 else 0.0, rss


def _linear_test(x: np.ndarray, y: np.ndarray, slope: float, rss1: float) -> str | None:
    """Why the window counts as near-linear ("F-test" or "tangent"), or None if it does not."""
    n = len(x)
    u = (x - x.min()) / max(x.max() - x.min(), 1e-300) * 2.0 - 1.0  # [-1, 1] for conditioning
    coef = np.polynomial.polynomial.polyfit(u, y, 3)
    rss3 = float(np.sum((y - np.polynomial.polynomial.polyval(u, coef)) ** 2))
    if rss3 > 0.0:
        f_stat = max(rss1 - rss3, 0.0) / 2.0 / (rss3 / (n - 4))
        if stats.f.sf(f_stat, 2, n - 4) > CURVATURE_P:
            return "F-test"
    du_dx = 2.0 / max(x.max() - x.min(), 1e-300)
    grid = np.linspace(-1.0, 1.0, 21)
    tangent = np.polynomial.polynomial.polyval(grid, np.polynomial.polynomial.polyder(coef)) * du_dx
    if slope > 0 and float(np.max(np.abs(tangent - slope))) <= TANGENT_TOL * slope:
        return "tangent"
    return None


def _smooth_strain(t: np.ndarray, x: np.ndarray, x_sd: float | None) -> tuple[np.ndarray, float | None]:
    """The strain smoothed along time, and the variance of the noise left in it.

    The hand moves smoothly on a 50 ms scale, so smoothing the strain loses no signal while it
    cuts the noise in the regressor, whose errors would otherwise flatten the fitted slope
    (regression dilution) and bend the curve at a window's ends."""
    dt = float(np.median(np.diff(t)))
    w = max(5, round(STRAIN_SMOOTH_S / dt) | 1)
    if w >= len(x):
        return x, None if x_sd is None else x_sd**2
    smooth = savgol_filter(x, w, 2, mode="interp")
    return smooth, None if x_sd is None else x_sd**2 * float(np.sum(savgol_coeffs(w, 2) ** 2))


def _linear_region(x: np.ndarray, y: np.ndarray, stress_f: float, x_noise_var: float | None) -> LineFit:
    """The near-linear region by the rule of sysid/__init__.py, and the line fitted over it."""
    width = max(3, len(y) // 100)
    env = np.maximum.accumulate(uniform_filter1d(y, size=width, mode="nearest"))
    levels = np.round(np.arange(LEVEL_LO, LEVEL_HI + 1e-9, LEVEL_STEP), 4)
    cross = np.searchsorted(env, levels * stress_f)  # first sample at or above each level
    best: tuple[float, float, LineFit] | None = None
    steepest: tuple[float, LineFit] | None = None
    for i, lo in enumerate(levels):
        for j in range(i + 1, len(levels)):
            hi = levels[j]
            if hi - lo < MIN_WIDTH - 1e-9:
                continue
            a, b = int(cross[i]), int(cross[j])
            if b - a < MIN_WINDOW_SAMPLES:
                continue
            xs, ys = x[a:b], y[a:b]
            slope, intercept, se, r2, rss = _ols(xs, ys)
            lam = 1.0
            if x_noise_var is not None:
                lam = float(np.clip(1.0 - x_noise_var / np.var(xs), 0.5, 1.0))
            line = LineFit(slope / lam, se / lam, intercept, r2, a, b, float(lo), float(hi), lam, "")
            if abs(hi - lo - MIN_WIDTH) < 1e-9 and (steepest is None or line.slope > steepest[0]):
                steepest = (line.slope, line)
            why = _linear_test(xs, ys, slope, rss)
            if why is None:
                continue
            key = (round(hi - lo, 4), line.slope)
            if best is None or key > (best[0], best[1]):
                best = (key[0], key[1], _with(line, why))
    if best is not None:
        return best[2]
    if steepest is None:
        raise ValueError("no window")
    return _with(steepest[1], "fallback")


def _with(line: LineFit, why: str) -> LineFit:
    return LineFit(line.slope, line.slope_se, line.intercept, line.r2, line.start, line.stop,
                   line.level_lo, line.level_hi, line.attenuation, why)


def fit_trial(trial: Trial) -> TrialFit:
    """Tare, failure point, near-linear region and modulus of one trial."""
    y_raw, x_raw = stress_strain(trial)
    t = trial.time_s
    notes: list[str] = []
    n_rest = _rest(y_raw)
    if n_rest:
        y = y_raw - np.median(y_raw[:n_rest])
        x = x_raw - np.median(x_raw[:n_rest])
        y_sd, x_sd = _detrended_sd(y[:n_rest]), _detrended_sd(x[:n_rest])
    else:
        n0 = max(3, min(10, len(y_raw) // 10))
        y, x = y_raw - np.median(y_raw[:n0]), x_raw - np.median(x_raw[:n0])
        y_sd = x_sd = None
        notes.append("no rest segment before loading: tared on the first samples, no noise estimate")
    if abs(float(np.min(y))) > abs(float(np.max(y))):
        y = -y  # a load recorded with the opposite sign
    end, stress_f, strain_f, fnotes = _failure(trial, t, y, x, y_sd)
    notes += fnotes
    if strain_f < 0:
        x, strain_f = -x, -strain_f
    if strain_f <= 0:
        raise _err(trial, end, "the motion channel does not move before the failure")
    xs, x_var = _smooth_strain(t, x, x_sd)
    try:
        line = _linear_region(xs[:end + 1], y[:end + 1], stress_f, x_var)
    except ValueError:
        raise _err(trial, None, "too few samples while loading to find a near-linear region "
                                f"(need {MIN_WINDOW_SAMPLES} in 20 % of the failure stress)") from None
    if line.linear_test == "fallback":
        notes.append("no window passed the linearity test: took the steepest 20 % window")
    if line.slope <= 0:
        raise _err(trial, None, f"fitted modulus {line.slope:.3g} Pa is not positive")
    return TrialFit(trial, y, x, line, end, stress_f, strain_f, n_rest, tuple(notes))


# ----------------------------------------------------------------------------- all trials

def combine(values: list[float], ses: list[float]) -> Estimate:
    """Median over trials; its standard error 1.2533 s / sqrt(n) from the spread between trials
    (n >= 2), or the one trial's own fit error (n = 1)."""
    v = np.asarray(values, dtype=float)
    se = MEDIAN_SE * float(np.std(v, ddof=1)) / math.sqrt(len(v)) if len(v) >= 2 else float(ses[0])
    return Estimate(float(np.median(v)), se, tuple(float(a) for a in v))


def identify(trials: list[Trial]) -> SysIdResult:
    """E, G, nu, the bending anisotropy and S_y from pull, bend and twist trials (rules:
    sysid/__init__.py). Raises ConfigError if a motion is missing."""
    fits = tuple(fit_trial(tr) for tr in trials)
    groups = {m: [f for f in fits if f.motion == m] for m in MOTIONS}
    for m, g in groups.items():
        if not g:
            raise ConfigError(f"sysid: no {m} trial among the {len(fits)} files; need at least one trial "
                              f"of each motion ({', '.join(MOTIONS)})")
    warnings: list[str] = []

    def modulus(m: str) -> Estimate:
        return combine([f.modulus_Pa for f in groups[m]], [f.line.slope_se for f in groups[m]])

    E, G, Eb = modulus("pull"), modulus("twist"), modulus("bend")
    nu_raw = E.value / (2.0 * G.value) - 1.0
    nu = min(max(nu_raw, 0.0), 0.5)
    nu_se = (1.0 + nu_raw) * math.hypot(E.se / E.value, G.se / G.value)
    if nu != nu_raw:
        warnings.append(f"Poisson ratio E/(2G) - 1 = {nu_raw:.3f} is outside the physical range [0, 0.5] "
                        f"(E = {E.value:.4g} Pa, G = {G.value:.4g} Pa); written as {nu:g}; check the pull "
                        "and twist trials")
    G_model = E.value / (2.0 * (1.0 + nu))  # the G the simulation will use with the written E and nu
    aniso = []
    for f in groups["bend"]:
        d, L = f.trial.stem_diameter_m, f.trial.root_length_m
        sec = RootSection(d)
        # K_bend measured = E_b I / L = anisotropy G A L  (eq. 1, our reading)
        aniso.append(f.modulus_Pa * sec.second_moment_m4 / (G_model * sec.area_m2 * L**2))
    a_est = combine(aniso, [f.line.slope_se / f.modulus_Pa * a for f, a in zip(groups["bend"], aniso, strict=True)])
    a_se = a_est.value * math.hypot(a_est.se / a_est.value, G.se / G.value)
    a_est = Estimate(a_est.value, a_se, a_est.values)

    vm = [f.von_mises_at_failure_Pa for f in fits]
    S = combine(vm, [0.0])
    by_motion = {m: float(np.median([f.von_mises_at_failure_Pa for f in g])) for m, g in groups.items()}
    for m, v in by_motion.items():
        if abs(v - S.value) > MODE_SPREAD_WARN * S.value:
            warnings.append(f"the {m} trials fail at a Von Mises stress of {v:.4g} Pa, {abs(v / S.value - 1):.0%} "
                            f"from the pooled S_y = {S.value:.4g} Pa: one threshold (eq. 3) fits these modes loosely")
    for f in fits:
        warnings += [f"{f.trial.source}: {n}" for n in f.notes]
    L_med = float(np.median([f.trial.root_length_m for f in fits]))
    return SysIdResult(fits, E, G, Eb, nu_raw, nu, nu_se, a_est, S, by_motion, L_med, tuple(warnings))
