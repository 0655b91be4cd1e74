# The paper's experiment (cloudaug experiment --config datasets/paper.yaml).
# dataset: the generate config every configuration starts from (ablations change one thing each).
# experiment: overrides of the profile (see cloudaug/experiment.py: ExperimentProfile).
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
experiment: {}
