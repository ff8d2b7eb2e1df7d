"""The PyBullet engine: everything that calls ``pybullet`` lives in this package.

PyBullet prints its build banner when first imported; it is imported here, quietly, so that no
command's output (or its one-line error) carries it.
"""

from .._native import quiet_native_output

with quiet_native_output():
    import pybullet  # noqa: F401
