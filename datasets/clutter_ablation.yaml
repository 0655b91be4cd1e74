# The paper's ablations in a cluttered town (issue 12): trained and driven in clutter01
# (town01's roads with parked cars in kerbside bays, poles, signs, fences and trees).
#   cloudaug experiment --config datasets/clutter_ablation.yaml --profile fast \
#       --only ours --only no_edge_filter [--only shift_only --only no_max_depth] \
#       --results docs/results/clutter_ablation
# The dataset section is paper.yaml's, as in unseen_from_clutter01.yaml, so a shared --cache
# reuses that run's drive, depth network, dataset and models for ours.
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
  record_town: clutter01
  eval_towns: [clutter01]
  depth_modes: [selfsup]
  perturbation_towns: [clutter01]
  perturbation: [0.0]
