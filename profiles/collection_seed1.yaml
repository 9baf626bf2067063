# A second, independent collection (issue 25, item 6): the default pipeline on the data of
# another collection seed (every episode's targets and modes are drawn anew), so that the
# headline's spread between collections is measured once, not assumed (docs/results.md):
#
#   python -m pipeline.tools.preset collection_seed1 --repro        # in .presets/collection_seed1/
collect:
  seed: 1
