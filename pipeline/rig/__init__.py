"""The simulated rig of the paper's Fig. 2: a DLO on a table held by two 3-DoF grippers.

Module map
----------
* :mod:`~pipeline.rig.sim`: the MuJoCo model (the ``sim`` section) and its cameras;
* :mod:`~pipeline.rig.control`: the 50 Hz trajectory generator and PD controller, in task space;
* :mod:`~pipeline.rig.robot`: :class:`~pipeline.rig.robot.SimRig`, physics, control and logging
  clocks on one step counter, and the :class:`~pipeline.rig.robot.Robot` interface a real rig implements.

Collection and evaluation drive it; the MCAP topics it logs are :mod:`pipeline.rawlog`'s.
"""
