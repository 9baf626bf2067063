"""Scripted data collection (paper §III-C, "Data Collection"): the sim rig -> raw MCAP logs.

Module map
----------
* :mod:`~pipeline.collect.collection`: the ``collect`` section, the scripted random
  motions of one episode and the collection's summary;
* :mod:`~pipeline.collect.sessions`: the plan of a collection's sessions (chains of episodes,
  each from a fresh rig) and their recording in worker processes.

Output: MCAP files in the :mod:`pipeline.rawlog` contract, read by :mod:`pipeline.ingest`.
"""
