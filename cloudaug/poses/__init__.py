"""Camera poses: pycolmap visual odometry or pose files, metric scale, trajectory metrics.

    estimate_poses(sequence, cfg, work_dir) -> PoseResult(T_wc, quality, points_world, ...)
    trajectory_metrics(T_est, T_gt) -> {ate_m, ate_pct_of_path, rot_err_deg, rpe_*, scale_error_pct}
"""
from cloudaug.poses.interp import interpolate_poses
from cloudaug.poses.metrics import align_sim3, apply_sim3, path_length, trajectory_metrics, umeyama
from cloudaug.poses.pipeline import PoseResult, estimate_poses, find_ground_truth, ground_truth_metrics
from cloudaug.poses.scale import scale_from_camera_height, scale_from_speed

__all__ = ["PoseResult", "estimate_poses", "trajectory_metrics", "umeyama", "align_sim3", "apply_sim3",
           "path_length", "interpolate_poses", "scale_from_camera_height", "scale_from_speed",
           "find_ground_truth", "ground_truth_metrics"]
