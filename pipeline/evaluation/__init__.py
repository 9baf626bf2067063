"""Policy evaluation on the paper's test protocol and three more (§IV-A "Testing Procedure", §IV-C/D/E, Table I).

Contract
--------
Each test sequence starts with the DLO stretched along the ``x = start_x_m``
(0.5 m) line, where tracking is initialised, and its goals follow without a
reset. Goals come from the held-out ``split.test`` episodes of a tracked
folder (``split.train`` only for tuning). Four named protocols
(:mod:`~pipeline.evaluation.protocol`) are run and scored:

* ``paper``: the first held-out goals in collection order that make 2
  straight, 3 convex and 3 concave goals, in collection order, 5 s each
  (Table I's headline numbers);
* ``inversion``: the same goals in the alternating ``sequence_pattern`` order;
* ``random``: seeded random balanced sequences (the order sensitivity);
* ``single``: every goal alone from the straight start, held ``single_hold_s``
  (15 s), which separates reachability from sequencing.

"Straight" means near the chord everywhere; S-shapes are a class of their
own, left out of the balanced sets. The policy is queried at
``policy_rate_hz`` (2 Hz); its 6-D action becomes the desired gripper poses
that the robot's 50 Hz trajectory generator + controller track. Every
sequence is recorded as one 20 Hz MCAP log in the topic contract of
:mod:`pipeline.rawlog.contract`, and the RMSE (eq. 2) of each goal is computed **from
that log** at the end of the goal's window, so logs recorded elsewhere are
scored the same way. Every policy (a training run's, the baseline, the
``do_nothing`` and ``end_pose_replay`` references) goes through the same path.

Inputs: a tracked folder (goals), a policy source, the ``sim``, ``rig``,
``logs`` and ``evaluate`` sections of params.yaml (``tracker`` in robot
mode). Outputs: the MCAP logs, a metrics JSON (per protocol and per goal,
:mod:`~pipeline.evaluation.metrics`) and, when the caller passes a writer,
a Rerun recording.

Module map
----------
* :mod:`~pipeline.evaluation.config`: :class:`EvaluateConfig` (the
  ``evaluate`` section), the mode, class, protocol and goal-split names, the
  errors;
* :mod:`~pipeline.evaluation.protocol`: goals (:func:`load_goal_pool`) and
  the protocols' sequences;
* :mod:`~pipeline.evaluation.policies`: the policy protocol, trained actors
  loaded as data (never policy.pt), Berenson's baseline as a policy, the ``do_nothing`` and
  ``end_pose_replay`` reference policies, and :class:`PolicySource`;
* :mod:`~pipeline.evaluation.rollout`: robots, shape sources (ground truth
  or online tracking) and the recorded rollout of one sequence;
* :mod:`~pipeline.evaluation.parallel`: the sequences spread over
  ``evaluate.workers`` processes (byte-identical logs for any count);
* :mod:`~pipeline.evaluation.scoring`: reading logs and scoring each goal;
* :mod:`~pipeline.evaluation.metrics`: the metrics (headline, ``random``,
  ``protocols``, ``selection_rmse_m``, the end-pose replay's ``reachability``) and
  the metrics file;
* :mod:`~pipeline.evaluation.evaluate`: :func:`evaluate_policy`, the one
  path of every evaluation (any policy source), and :func:`rescore_logs`;
* :mod:`~pipeline.evaluation.tuning`: the baseline's (k, gain) grid tuned on
  selection goals only (validation goals where there is a validation split,
  else training goals).

``config``, ``protocol``, ``scoring`` and ``metrics`` are light (no MuJoCo,
OpenCV or torch): the report and :mod:`pipeline.edges.rerun_viz` import them. The
command line and MLflow are at the edge, in ``pipeline/edges/evaluation_stage.py``. This
file imports nothing, so importing a light submodule stays light.
"""
