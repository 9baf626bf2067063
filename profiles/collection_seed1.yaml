# A second, independent collection (issue 25, item 6): Table I's pipeline on the data of another
# collection seed (every episode's targets and modes are drawn anew), so that the headline's
# spread between collections is measured once, not assumed (docs/results.md):
#
#   python -m pipeline.tools.preset collection_seed1 --repro        # in .presets/collection_seed1/
#
# Only what Table I needs: the 8x datasets, their train groups (the alpha grid on validation
# goals, then the chosen alpha's seeds), the tuned baseline and the references in sim mode. The
# 1x/4x augmentation sweep and robot mode are the default's (about 15 min less).
collect:
  seed: 1
ratios: [8]
experiments:
  soft-8x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  soft-8x-a0p1-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.1, seed: 0, strategy: intra}
  soft-8x-a0p3-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  soft-8x-a1p0-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  soft-8x-sel-s1: {study: table1, material: soft, ratio: 8, alpha: select, seed: 1, strategy: intra}
  soft-8x-sel-s2: {study: table1, material: soft, ratio: 8, alpha: select, seed: 2, strategy: intra}
  elastic-8x-a0p1-s0: {study: elastic, material: elastic, ratio: 8, alpha: 0.1, seed: 0, strategy: intra}
  elastic-8x-a0p3-s0: {study: elastic, material: elastic, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  elastic-8x-a1p0-s0: {study: elastic, material: elastic, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  elastic-8x-a2p5-s0: {study: elastic, material: elastic, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  elastic-8x-sel-s1: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 1, strategy: intra}
  elastic-8x-sel-s2: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 2, strategy: intra}
train_groups:
  soft-8: {material: soft, ratio: 8}
  elastic-8: {material: elastic, ratio: 8}
