"""Policy evaluation on the paper's test protocol (§IV-A "Testing Procedure", §IV-C/D, Table I).

Contract
--------
Each test starts with the DLO stretched along the ``x = start_x_m`` (0.5 m)
line, where tracking is initialised. A sequence of ``n_shapes`` (8) goal
shapes, taken from the held-out ``split.test`` episodes of a tracked folder,
follows without a reset, each held ``hold_s`` (5 s, 40 s in all). The policy
is queried at ``policy_rate_hz`` (2 Hz); its 6-D action becomes the desired
gripper poses that the robot's 50 Hz trajectory generator + controller
track. Every sequence is recorded as one 20 Hz MCAP log in the topic
contract of :mod:`pipeline.logs`, and the RMSE (eq. 2) of each goal is
computed **from that log** at the end of the goal's window, so logs recorded
elsewhere are scored the same way. The paper sequence gives Table I's
numbers; seeded random sequences (beyond the paper) measure how much the
order of the goals matters (§IV-E).

Inputs: a tracked folder (goals), a policy source, the ``sim``, ``rig``,
``logs`` and ``evaluate`` sections of params.yaml (``tracker`` in robot
mode). Outputs: the MCAP logs, a metrics JSON and, when the caller passes a
writer, a Rerun recording.

Module map
----------
* :mod:`~pipeline.evaluation.config`: :class:`EvaluateConfig` (the
  ``evaluate`` section), the mode, class and goal-split names, the errors;
* :mod:`~pipeline.evaluation.protocol`: goals (:func:`load_goal_pool`) and
  sequences (the paper sequence and the seeded random ones);
* :mod:`~pipeline.evaluation.policies`: the policy protocol, policy.pt
  loading, Berenson's baseline as a policy, the ``do_nothing`` and
  ``pose_oracle`` reference policies, and :class:`PolicySource`;
* :mod:`~pipeline.evaluation.rollout`: robots, shape sources (ground truth
  or online tracking) and the recorded rollout of one sequence;
* :mod:`~pipeline.evaluation.scoring`: reading logs, per-goal scores, the
  metrics and the metrics file;
* :mod:`~pipeline.evaluation.evaluate`: :func:`evaluate_policy`, the one
  path of every evaluation (any policy source), and :func:`rescore_logs`.

``config``, ``protocol`` and ``scoring`` are light (no MuJoCo, OpenCV or
torch): the report and :mod:`pipeline.viz` import them. The command line and
MLflow are at the edge, in ``stages/_evaluation.py``. This file imports
nothing, so importing a light submodule stays light.
"""
