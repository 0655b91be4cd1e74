# Generalisation to unseen and cluttered towns
# (cloudaug experiment --config datasets/unseen_towns.yaml).
# dataset: the generate config every configuration starts from (as in paper.yaml).
# experiment: overrides of the profile (cloudaug/experiment.py: ExperimentProfile).
# The training drives are two recordings of the generated town seed:8, 300 frames each: its
# tour (the loop counter-clockwise, turning into each branch) and tour_cw (the same clockwise),
# each from 30 m before its first junction turn. One direction alone holds bends of one sign
# only (a 300-frame tour: 20 % of the labels in left bends, none in right ones), and its
# models kept 0.42-0.69 of town01's frames on lane (docs/results/levers.md), whose
# evaluation route (loop_cw) bends mostly right;
# with both, the data pass junctions straight on, turn into a branch, approach a T-junction
# from the stem and take bends of both signs.
# Every evaluation town is one the model never saw, a cluttered one among them. Town
# names: town01 | town02 | clutter01 | seed:N, optionally :clutter=0|1|2
# (docs/simulator.md).
# The report's table has a column per town; the mean column covers them all.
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
  record_town: "seed:8"
  record_routes: [tour, tour_cw]
  # five towns x 20 starts x 3 seeds = 15 closed-loop runs of ~3-4 min each on 2 cores; add
  # "seed:1003" and clutter01 (town01 with parked cars, poles, trees) for a wider sweep
  eval_towns: [town01, town02, "seed:1001", "seed:1002", "seed:1004:clutter=2"]
  depth_modes: [selfsup]    # the self-supervised column only: the goal is about it
  perturbation_towns: [town01]
  perturbation: [0.0]       # the steering-noise study is paper.yaml's
  goal_mean: 0.9            # issue 12's goal on towns the training drive never saw ...
  goal_min_start: null      # ... on the mean: no per-start floor
