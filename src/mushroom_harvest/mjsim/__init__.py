"""The MuJoCo engine of the uprooting task: every ``mujoco`` call lives in this package.

``model.py`` generates the model from a ``Scene`` and a ``Config`` (``MjSpec``), ``uproot.py`` is
the master and its batched rollouts (``mujoco.rollout``) with the failure scheme, ``experiments.py``
the virtual load experiments that hold it to eq. 1-3.
"""
