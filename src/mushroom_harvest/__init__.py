"""Robotic button-mushroom harvesting: Real2Sim2Real with MPPI-based uprooting planning.

The package imports no physics engine: ``sim/`` (PyBullet) and ``mjsim/`` (MuJoCo) load theirs
when they are imported, so the planner (``planning.mppi``), the task and the configuration work
without either.
"""

__version__ = "0.1.0"
