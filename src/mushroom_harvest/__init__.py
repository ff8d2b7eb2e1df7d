"""Robotic button-mushroom harvesting: Real2Sim2Real with MPPI-based uprooting planning."""

from ._native import quiet_native_output

__version__ = "0.1.0"

# PyBullet prints its build banner when first imported; import it here, quietly, so that no
# command's output (or its one-line error) carries it.
with quiet_native_output():
    import pybullet  # noqa: F401
