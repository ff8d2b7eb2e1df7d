"""The "real world": the Franka Panda arm (panda.py) and the cell with true mushroom parameters
that executes and judges picks (world.py)."""
