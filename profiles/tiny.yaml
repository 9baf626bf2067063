# Tiny end-to-end profile: every stage on minutes of CPU. Used by
# tests/test_pipeline_e2e.py on a copy of the repo.
collect:
  n_episodes: 14
  progress: false
