"""The raw-log contract: which topics, message types and rates a rig's MCAP files carry.

Module map
----------
* :mod:`~pipeline.rawlog.contract`: the topics and their ROS 2 (CDR) message types, the writer
  the sim rig records with and the reader ingest and scoring use (the ``logs`` section);
* ``ros2_msgdefs.json``: the ROS 2 message definitions, so no ROS install is needed.

A real rig's recording that follows this contract is ingested like the sim's.
"""
