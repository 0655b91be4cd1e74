# Generalisation from the paper's training drive to generated towns it never saw
# (cloudaug experiment --config datasets/unseen_from_town01.yaml --only ours).
# The dataset section is paper.yaml's, so the training drive (300 frames of town01), its
# depth network, the datasets and the models are the paper experiment's, and a shared
# --cache reuses them: only the evaluations are new. Beside unseen_towns.yaml, whose
# training town (seed:8) has few bends, this asks whether a drive that bends often, both
# ways, carries to towns of other layouts, lane widths and scenery.
dataset:
  seed: 0
  clouds:
    max_depth: 20.0
  trajectories:
    num: 10
    min_offset: -2.0
    max_offset: 2.0
    fill_in: missing
    # heading perturbations (beyond the paper): each lateral sample also seen from a camera
    # turned by -6 and +6 degrees, labelled by the same look-ahead geometry. A drifting car has
    # a heading error too; on town01 they lifted ours from 0.88 to 0.95 (docs/results/levers.md)
    yaw_deg: [-6, 6]
  labels:
    lookahead_m: 5.0
    wheelbase_m: 2.5        # the simulator car's; alpha = 2 L / lookahead^2 (pure pursuit)
    max_steer_rad: 0.6
  output:
    # held-out blocks over the whole drive: the last 10 % + 10 % of one 300-frame drive are one
    # bend each, and early stopping on them picked near-constant models (docs/dataset_format.md)
    split_by: blocks
experiment:
  eval_towns: ["seed:1001", "seed:1002", "seed:1003", "seed:1004:clutter=2"]
  depth_modes: [selfsup]
  perturbation_towns: ["seed:1001"]   # unused: no perturbation study
  perturbation: [0.0]
  goal_mean: 0.9            # issue 12's goal on towns the training drive never saw ...
  goal_min_start: null      # ... on the mean: no per-start floor
