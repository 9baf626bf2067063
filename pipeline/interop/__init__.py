"""The project seen through other libraries' interfaces: Gymnasium and Minari.

Module map
----------
* :mod:`~pipeline.interop.env`: a goal-conditioned Gymnasium environment around the sim rig;
* :mod:`~pipeline.interop.registration`: its env id ``dlo_offline_gcrl/DloShape-v0``, registered once;
* :mod:`~pipeline.interop.minari`: the goal-relabelled datasets and the test episodes as Minari datasets.

No DVC stage imports it; :mod:`pipeline.tools.export_minari` is its command.
"""
