"""System identification: the root's E, nu, bending anisotropy and S_y from stress-strain trials.

The paper (section III-A, Fig. 4) measures pulling, bending and twisting trials on real mushrooms
(force sensors on a picker's fingers, a motion tracker on the cap) and takes the Young modulus,
the Poisson ratio and the yield stress by linear regression over the near-linear part of each
stress-strain curve. This package does that for a researcher's own measurements::

    mushroom-harvest sysid DATA... --out params.yaml [--plot fig4.png] [--scale S] [--config base.yaml]
                                   [--root-length config|measured]

DATA are trial files or folders of them; with none, the shipped synthetic sample
(``data/sysid_sample``) is used, so the command runs out of the box. Modules: ``reader`` (format
and validation), ``fit`` (the rules below), ``synthetic`` (the generator of test data),
``plot`` (the figure), ``commands`` (the command and params.yaml).

Trial file format
-----------------
One CSV file per trial. Comment lines at the top, ``# key: value``, give the specimen; then a
column line, then one row per sample::

    # synthetic: yes, ...              (any other `# key: value` or free comment is kept / ignored)
    # motion: bend                     pull | bend | twist
    # stem_diameter_m: 0.015           d, the stem (= root) diameter
    # root_length_m: 0.010             L, the length of the root rod the strain is measured over
    # lever_height_m: 0.035            bend only: height above the root where the side force acts
    time_s,force_N,torque_Nm,displacement_m,rotation_rad
    0.000000,0.00213,,,0.00041
    ...

All five columns must be present (any order; extra columns are ignored); a column the motion does
not use may be empty. The motion uses two channels:

=======  ======================================  ======================================
motion   load                                    motion
=======  ======================================  ======================================
pull     ``force_N``: axial force                ``displacement_m``: axial displacement
bend     ``force_N``: side force at lever height ``rotation_rad``: stem rotation at the root
twist    ``torque_Nm``: torque about the axis    ``rotation_rad``: twist angle
=======  ======================================  ======================================

Each trial starts with the specimen at rest (best: 0.1 s or more) and runs until the root fails.
Signs are free: a channel recorded negative in the loading direction is flipped. The reader
rejects, with one line naming the file, the line and the problem (``mushroom-harvest`` exits
with code 2, no traceback): a missing or unknown ``motion``; a missing, non-numeric,
non-positive or implausible (over 1 m) geometry field; a missing or duplicated column; a row
with the wrong number of fields; an empty, non-numeric, NaN or infinite value in a used column;
a ``time_s`` that does not increase; fewer than 20 samples. A trial whose load never falls
below half its peak after the peak (no failure recorded) is rejected the same way.

Stress and strain (r = c = d/2, A = pi d^2/4, I = pi d^4/64, J = pi d^4/32)
-------------------------------------------------------------------------
- pull: ``sigma = N / A``, ``epsilon = delta / L``; slope E.
- bend: ``sigma = M c / I`` with ``M = F h`` (h = lever height), ``epsilon = theta c / L``;
  slope E_b, the bending modulus, so the specimen's bending stiffness is
  ``K_bend = M / theta = E_b I / L``.
- twist: ``tau = T r / J``, ``gamma = phi r / L``; slope G.

Rules, per trial (constants in ``fit.py``)
------------------------------------------
1. Rest and tare. The rest segment ends where the load (11-sample moving average) first leaves
   +-5 % of its peak change from the first samples; its first 80 % (at least 10 samples) give
   the zero of both channels (median) and each channel's noise (sd about a straight line).
   Without a rest segment the first samples are the zero and no noise estimate exists.
2. Failure point. The root has failed where the stress, after its maximum, first falls below
   half that maximum. The failure stress is the value at the last sample before that drop of a
   quadratic in time fitted to the last 5 % of the loading (at least 10 samples); a last sample
   more than 4 noise sd below the quadratic is taken as part of the drop and dropped (repeated).
   A quadratic, not the raw maximum, because the maximum of noisy samples is biased upward by
   about two noise sd. The failure strain comes the same way (a line in time).
3. Strain smoothing. The strain is smoothed along time (Savitzky-Golay, 2nd order, 50 ms): the
   hand moves smoothly on that scale, and noise in the regressor would flatten the slope
   (regression dilution) and bend a window's ends, which the linearity test would see.
4. Near-linear region (the stated rule). Candidate windows run between two levels of the
   loading curve, on a grid of 5 % of the failure stress from 5 % to 95 %, at least 20 % wide
   and with at least 20 samples; a level is crossed at the first sample where the running
   maximum of the (lightly smoothed) stress reaches it, so samples are chosen by time, not by
   their noisy stress. A window is *near-linear* if a cubic in strain fits it no better than a
   line (F-test, p > 0.01) or the cubic's tangent stays within 2 % of the line's slope across
   the window (curvature either undetectable or negligible). The region is the widest
   near-linear window; among equally wide ones, the steepest. If none passes, the steepest 20 %
   window is used and a warning says so. This excludes the toe (fibres straightening) and the
   softening before failure, whose curvature shows as soon as the data resolve it.
5. Modulus. Least squares of stress on (smoothed) strain over the region: slope, its standard
   error, R^2. The slope is divided by the reliability ratio ``1 - var(strain noise) / var(strain
   in the window)`` (the classical errors-in-variables correction, strain noise from step 1
   after smoothing; clipped to >= 0.5), as is its standard error.

Combining trials
----------------
- E = the median of the pull trials' slopes; G = the median of the twist trials'; E_b = the
  median of the bend trials'. A median, because one bad specimen (a bruised stem, a slipping
  finger) must not move the result. Its standard error is ``1.2533 s / sqrt(n)`` from the spread
  s between trials (n >= 2), or the single trial's fit error (n = 1).
- nu = E / (2 G) - 1 with its error propagated from E and G. It must lie in the physical range
  [0, 0.5]; a value outside is *clamped* to the nearest bound, and a warning line (with the raw
  value, E and G) is printed and written into params.yaml. Clamping, not an error, because
  nu = E/(2G) - 1 amplifies errors ~4x and a soft tissue near 0.5 can land just outside.
- bend_anisotropy, per bend trial, is the measured bending stiffness over eq. 1's isotropic
  ``G A L`` (our reading of the bending term, ``mushroom/model.py``):
  ``a = K_bend / (G A L) = E_b I / (G A L^2)``, with G = E / (2 (1 + nu)) from the *written*
  E and nu (so that eq. 1 at the specimen's d and L and the measured E gives back the measured
  K_bend, exactly when nu was not clamped), then the median over the bend trials. The paper sets it by hand to 1/5.
- S_y = the median, over *all* trials of all motions, of the Von Mises stress at failure (eq. 2
  with the one component each motion loads): ``N / A`` for a pull, ``M c / I`` for a bend,
  ``sqrt(3) T r / J`` for a twist. Eq. 3 has one threshold for every stress state, so each
  failure is one sample of it; the median of the pooled samples is robust to a bad trial, and
  a motion with more trials weighs more because it says more. The per-motion medians are
  reported, and a warning is given where one lies more than 25 % from the pooled value (then a
  single Von Mises threshold describes these mushrooms loosely).
- The command needs at least one trial of each motion.

params.yaml and the kinodynamic scaling
---------------------------------------
The output is a configuration fragment that ``load_config`` (and every ``--config`` option)
accepts as it is::

    mushroom:
      measured_young_modulus_Pa: 4.95e5    # E as fitted
      young_modulus_Pa: 9.9e4              # E * scale, what the simulation uses
      poisson_ratio: 0.294
      bend_anisotropy: 0.2
      yield_stress_Pa: 7985

preceded by comments giving every value with its error and its derivation, the scale and where
it came from, the standing check below and any warning. The paper lowers E from the measured
~0.5 MPa to tens of kPa so a 1 ms physics step stays stable ("kinodynamically equivalent").
The scale is explicit: ``--scale``, by default the base configuration's
``young_modulus_Pa / measured_young_modulus_Pa`` (the defaults' ratio, or ``--config``'s), and
both the measured and the scaled E are written. nu and the anisotropy are ratios and carry over.
S_y is not scaled: the grip-friction window of the AB test (README, "Parameters and why") pins it in
absolute terms, while E only sets how far the root deflects before it fails (failure strain
S_y / E, 1 / scale times larger in simulation than in the measurement).

Root length. A specimen's ``root_length_m`` is the length its strain is measured over; it
cancels out of the moduli, which are material properties. The simulation's ``root_length_m``
is the rod of eq. 1 there (by default the root zone, 0.015 m), a modelling choice tied to the
standing bound ``K_bend > m g h``. By default (``--root-length config``) the fragment leaves it
out, so the simulation keeps its rod and takes the identified material. Note what that means
for bending: eq. 1's ``G A L`` grows with L while a real beam's ``E I / L`` falls, so the
anisotropy factor identified on a 10 mm root gives a 15 mm simulated rod 1.5 times the
specimen's bending stiffness (at the scaled E); that is eq. 1's reading, not the fit.
``--root-length measured`` writes the specimens' median root length instead, which makes the
simulated K_pull, K_bend, K_rot those of the specimens times the scale - and usually fails the
standing bound (the mushroom topples); the command prints the check for the default mushroom.

Synthetic data and the shipped sample
-------------------------------------
``synthetic.py`` documents the generator: a toe-linear-softening law with a brittle failure at
S_y (Von Mises) in each motion, a hand whose speed wanders, sensor noise, drift and offset.
``data/sysid_sample`` (3 trials per motion, every header labelled synthetic and carrying the
truth) is made by ``scripts/make_sysid_sample.py`` with fixed seeds.

Accuracy on synthetic campaigns (``identify(synthetic_campaign(seed, n, Material(),
Sensors(noise=..., drift=0.005)))`` for seeds 0-29: E 0.5 MPa, nu 0.3, anisotropy 0.2, S_y
8 kPa, 500 Hz, drift 0.5 % of the peak), worst error over the 30 seeds:

=========================  =====  =====  ==========  ====
trials per motion, noise   E      nu     anisotropy  S_y
=========================  =====  =====  ==========  ====
3, 0.5 % of the peak       1.1 %  6.4 %  1.7 %       0.5 %
3, 2 %                     1.3 %  11 %   2.6 %       0.8 %
5, 0.5 %                   1.1 %  6.4 %  1.4 %       0.5 %
5, 2 %                     1.2 %  9.1 %  1.6 %       0.6 %
=========================  =====  =====  ==========  ====

nu is the hard one: it is ``E / (2 G) - 1``, so 1 % on E or G is 4.3 % on nu, and sensor
drift, which no rule here removes, sets most of its floor. Between real specimens E varies far
more than that, and E and G come from different mushrooms: the shipped sample's 5 % biological
variation alone moves nu to 0.40 +- 0.06 (truth 0.3). Identify nu from many trials.
"""

from .fit import SysIdResult, TrialFit, fit_trial, identify
from .reader import Trial, load_trial, load_trials

__all__ = ["SysIdResult", "Trial", "TrialFit", "fit_trial", "identify", "load_trial", "load_trials"]
