"""Colour as a cue: white caps on dark casing, judged against the bed's own casing colours.

An RGB-D camera sees button mushrooms as near-white on a dark brown casing. The cue is not a
fixed threshold (a bed's casing may be wetter, drier, lit differently, a camera white-balanced
otherwise): each point's luminance is compared with the distribution of the points that lie on
the casing *of this scan*, by the modified z-score ``M = 0.6745 (Y - median) / MAD`` of
Iglewicz & Hoaglin (1993, "How to detect and handle outliers", ASQC), whose rule flags
``M > 3.5`` as not of the distribution. The points brighter than the casing by that much are the
bright class (caps, stems); a point is *cap-like* when it is among them and nearer in luminance
to their median than to the casing's (the nearest-class-median rule), so a lump of casing a shade
lighter than the rest stays casing whatever the casing's spread. The rest are casing-like.
Luminance is Rec. 709's ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` (ITU-R BT.709-6), on the colours
as the cloud holds them (0-1).
"""

from __future__ import annotations

import numpy as np

LUMA = np.array([0.2126, 0.7152, 0.0722])   # ITU-R BT.709 luminance weights
CAP_Z = 3.5                                  # Iglewicz & Hoaglin's outlier bound on the modified z-score
MAD_FLOOR = 1.0 / 255.0                      # an 8-bit colour's step: the least spread a casing is given
MIN_CASING_POINTS = 100                      # fewer points say nothing of a class's colours


def luminance(colors: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of RGB colours in [0, 1], (N,)."""
    return np.asarray(colors, dtype=float)[:, :3] @ LUMA


def cap_likeness(colors: np.ndarray, casing: np.ndarray) -> np.ndarray | None:
    """Per point, the modified z-score of its luminance against that of the points ``casing``
    (a mask: points on the casing surface); None when too few casing points or no colours."""
    if colors is None or len(colors) != len(casing) or casing.sum() < MIN_CASING_POINTS:
        return None
    y = luminance(colors)
    ref = y[casing]
    med = float(np.median(ref))
    mad = max(float(np.median(np.abs(ref - med))), MAD_FLOOR)
    return 0.6745 * (y - med) / mad


def cap_like(colors: np.ndarray | None, casing: np.ndarray) -> np.ndarray | None:
    """Per point, whether its colour marks it as a cap (or stem) rather than casing: brighter than
    the casing by a modified z-score over ``CAP_Z``. None without colours."""
    if colors is None:
        return None
    z = cap_likeness(colors, casing)
    if z is None:
        return None
    bright = z > CAP_Z
    if bright.sum() < MIN_CASING_POINTS:
        return bright
    y = luminance(colors)
    middle = 0.5 * (float(np.median(y[casing])) + float(np.median(y[bright])))
    return bright & (y > middle)
