"""Arm motion for a pick: IK and collision checks on the perceived cell (model.py), RRT-Connect
(rrt.py), time parameterisation within the Panda's limits (trajectory.py), a whole pick (pick.py)."""
