"""Ingest: raw 20 Hz MCAP logs (sim or real rig) -> 10 Hz Parquet episodes, split train/val/test.

Module map
----------
* :mod:`~pipeline.ingest.config`: the ``ingest`` section (:class:`~pipeline.ingest.config.IngestConfig`),
  on its own so that every other module imports it without a circle;
* :mod:`~pipeline.ingest.sources`: the MCAP files under a folder, in reading order;
* :mod:`~pipeline.ingest.align`: one episode's samples aligned to the 10 Hz frames;
* :mod:`~pipeline.ingest.quality`: what was read, kept and skipped, and why;
* :mod:`~pipeline.ingest.output`: the output folder, built aside and swapped in whole, and its split;
* :mod:`~pipeline.ingest.ingestion`: :func:`~pipeline.ingest.ingestion.ingest_logs`, the orchestrator.

Episodes follow :data:`pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`.
"""
