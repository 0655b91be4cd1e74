# Ours with traffic (issue 17): trained on a drive with moving vehicles, driven among them
# (cloudaug experiment --config datasets/traffic.yaml --only ours).
# The dataset section is paper.yaml's with the dynamic-point fill-in and the moving-object
# filter. The training drive is clutter01 (town01's roads with parked cars, poles, trees and
# signs), 300 frames with 10 moving vehicles; every closed-loop episode has 10 of its own,
# and touching one is a collision that ends the episode.
dataset:
  seed: 0
  clouds:
    max_depth: 20.0
    # no points from moving vehicles in any cloud, in training and at run time (cloudaug/moving.py;
    # docs/results/traffic.md). --set dataset.clouds.drop_moving=false (and moving_frames=past) is the run without it
    drop_moving: true
    # generation judges each frame by the later frames too (the drive is recorded; the closed
    # loop has the past only): 90 % of the vehicle pixels in the training clouds instead of 73 %.
    # --set dataset.clouds.moving_frames=past is the run with the past only
    moving_frames: past_and_future
  trajectories:
    num: 10
    min_offset: -2.0
    max_offset: 2.0
    # the dynamic-point test: points of moving vehicles are not copied from preceding frames
    # into the base frame's time (docs/results/traffic.md: 0.19 % ghosts with missing, 0 with it)
    fill_in: missing_static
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
  record_traffic: 10
  eval_traffic: 10
  eval_towns: [clutter01, town02]
  depth_modes: [selfsup]
  perturbation_towns: [clutter01]
  perturbation: [0.0]
  goal_mean: 0.9            # issue 17: ours >= 0.9 with traffic, self-supervised depth
  goal_min_start: null
  goal_towns: [clutter01]   # the issue's town01 with parked cars and traffic; town02 is reported beside it
  # the fast profile's 15 epochs leave the traffic drive's nets unconverged (training loss
  # still falling; one seed of six leaned 0.16 m on its own drive and drove 0.66): with 30 the
  # six seeds drive clutter01 among traffic at 0.86-0.92 instead of 0.66-0.89 (docs/results/traffic.md)
  epochs: 30
