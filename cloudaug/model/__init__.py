"""Steering models: the PointNet regressor, its trainer, closed-loop inference, RGB baselines.

    from cloudaug.model import train_pointnet, load_policy
    res = train_pointnet("drive.zarr", "model.pt", profile="fast")   # best checkpoint -> model.pt
    policy = load_policy("model.pt", depth="gt")                     # Steerer
    delta = policy(rgb, depth, T_wc)                                 # rad, clipped to the limit

See docs/model.md.
"""
from cloudaug.model.baseline import (RGB_PROFILES, RGBCNN, RGBCNNConfig, RGBPolicy, load_drive,
                                     train_rgb_baseline)
from cloudaug.model.checkpoint import (KINDS, POINTNET_KIND, RGBCNN_KIND, load_checkpoint,
                                       save_checkpoint)
from cloudaug.model.pointnet import PointNet, PointNetConfig
from cloudaug.model.steerer import Steerer, load_policy
from cloudaug.model.train import (PROFILES, Profile, TrainConfig, TrainResult, evaluate, get_profile,
                                  load_pointnet, train_pointnet)

__all__ = [
    "PointNet", "PointNetConfig", "PROFILES", "Profile", "TrainConfig", "TrainResult", "get_profile",
    "train_pointnet", "evaluate", "load_pointnet", "Steerer", "load_policy", "load_checkpoint",
    "save_checkpoint", "KINDS", "POINTNET_KIND", "RGBCNN_KIND", "RGBCNN", "RGBCNNConfig", "RGBPolicy",
    "RGB_PROFILES", "train_rgb_baseline", "load_drive",
]
