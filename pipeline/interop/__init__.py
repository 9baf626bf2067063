"""The project seen through other libraries' interfaces: Gymnasium and Minari.

Module map
----------
* :mod:`~pipeline.interop.env`: a goal-conditioned Gymnasium environment around the sim rig;
* :mod:`~pipeline.interop.registration`: its env id ``dlo_offline_gcrl/DloShape-v0``, registered once;
* :mod:`~pipeline.interop.minari`: the goal-relabelled datasets and the test episodes as Minari datasets.

``stages/export_minari.py`` (the ``export_minari@<material>`` stage) exports Table I's datasets;
:mod:`pipeline.tools.export_minari` exports any other by hand.
"""
