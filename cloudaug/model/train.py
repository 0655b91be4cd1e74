"""Training the PointNet regressor: model profiles, the training step, validation, checkpoint.

``train_pointnet(dataset, out)`` takes a dataset path (read through ``cloudaug.data``) or
any torch Dataset whose items are dicts ``{"points": (N, 3), "dx": ()}`` (or tuples
``(points, dx, ...)``). Each epoch it trains with Adam on MSE(Δx) and evaluates loss and
MAE on the validation split; the epoch loop shared with the RGB trainer
(``cloudaug.model.loop.fit``) keeps the best weights (written to ``out`` on every
improvement) and stops early after ``patience`` epochs without improvement.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from collections.abc import Sized
from pathlib import Path
from typing import Any, Callable, cast

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from cloudaug import CloudaugError, __version__
from cloudaug.config import CloudsConfig, Config, LabelsConfig, config_from_dict
from cloudaug.geometry import Camera
from cloudaug.model.checkpoint import FORMAT_VERSION, POINTNET_KIND, load_checkpoint, save_checkpoint
from cloudaug.model.loop import fit
from cloudaug.model.pointnet import PointNet, PointNetConfig
from cloudaug.model.schedule import CosineSchedule


@dataclass
class TrainConfig:
    num_points: int = 1024      # points fed per cloud (random subset of the stored N when smaller)
    epochs: int = 8
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    min_lr_ratio: float = 0.05  # cosine schedule from lr down to lr * min_lr_ratio
    patience: int = 3           # early stopping: epochs without a better val loss
    bf16: bool | None = None    # bf16 autocast for the forward pass; None = where the device computes
                                # bf16 natively (native_bf16): emulated bf16 on an AVX2 CPU ran the
                                # fast profile 7.6x slower than fp32 (docs/results/model_speed.md)
    critical_points: bool = True  # max-pool gradient through the argmax points only (exact, faster;
                                  # PointNet.critical_points); False = plain dense autograd
    mirror: bool = False        # augmentation: mirror x (points x -> -x, dx -> -dx), p = 0.5
    # augmentations for the depth network's errors (labels come from the poses, so they stay):
    scale_jitter: float = 0.0   # each cloud scaled by a factor uniform in [1 - j, 1 + j] (global depth scale error)
    depth_noise: float = 0.0    # each point moved along its ray by a factor 1 + N(0, sigma) (per-pixel depth error)
    # augmentation for roadsides that open (junction mouths, driveways, gaps between parked cars):
    # with this probability a cloud loses every point beyond a lateral distance on one side within
    # a band of depth (side_cutout); the lane, and so the label, stays
    side_cutout: float = 0.0
    # augmentation for roadsides set back from the lane (parking bays, shoulders, wider roads):
    # with this probability one side's points beyond a lateral distance from the reference
    # path move outward, within a band of depth (roadside_shift); the label stays
    roadside_shift: float = 0.0
    # imbalanced labels (one drive's bends mostly turn one way): each sample's squared error
    # weighted by the smoothed density of its Δx to the power -label_balance, weights
    # averaging 1 over the training set (label_balance_weights); 0 = plain MSE, 0.5 = the
    # square-root inverse of Yang et al. 2021's label distribution smoothing
    label_balance: float = 0.0
    feature_transform_weight: float = 0.001
    # exponential moving average of the weights (and BatchNorm statistics) per optimiser
    # step; validation, the best epoch and the checkpoint use the average (0 = off). 0.998
    # lowered ours on town01 by 0.03 (docs/results/levers.md), so it stays off
    ema_decay: float = 0.0
    workers: int = 0            # DataLoader workers (0 = in-process; the CPU is usually shared)
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None  # torch intra-op threads while training (None = torch's default)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def depth_error_augment(pts: torch.Tensor, scale_jitter: float, depth_noise: float,
                        gen: torch.Generator) -> torch.Tensor:
    """(B, N, 3) camera-frame clouds as a depth network with errors might give them: every
    point of cloud b scaled by one factor in [1 - scale_jitter, 1 + scale_jitter], then each
    by its own 1 + N(0, depth_noise), along its ray from the camera (so it stays on its pixel)."""
    B, N, _ = pts.shape
    f = 1 + scale_jitter * (2 * torch.rand(B, 1, 1, generator=gen) - 1)
    if depth_noise > 0:
        f = f * (1 + depth_noise * torch.randn(B, N, 1, generator=gen)).clamp(min=0.05)
    return pts * f


# side_cutout's random region, as fractions of the clouds' max distance (so a 1:10 robot's
# 2 m clouds lose a 0.4-1.2 m band as a car's 20 m clouds lose 4-12 m): the lateral distance
# beyond which points go, the band's length along the view, and where it starts (0..1)
CUTOUT_LATERAL = (0.05, 0.2)
CUTOUT_LENGTH = (0.2, 0.6)


def side_cutout(pts: torch.Tensor, prob: float, max_distance: float,
                gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) camera-frame clouds (x right, z forward) where, with probability `prob` per
    cloud, one side has opened: every point with side * x beyond a lateral distance and z in
    a band [z0, z0 + length) is replaced by a copy of one of the cloud's other points, so N
    stays and a max-pooling net sees exactly the cloud without them. A cloud that would keep
    fewer than a quarter of its points is left whole. Returns (clouds, removed mask (B, N))."""
    B, N, _ = pts.shape

    def uniform(lo_hi: tuple[float, float]) -> torch.Tensor:
        lo, hi = lo_hi
        return (lo + (hi - lo) * torch.rand(B, 1, generator=gen)) * max_distance

    apply = torch.rand(B, 1, generator=gen) < prob
    side = torch.where(torch.rand(B, 1, generator=gen) < 0.5, -1.0, 1.0)
    lateral, length, z0 = uniform(CUTOUT_LATERAL), uniform(CUTOUT_LENGTH), uniform((0.0, 1.0))
    x, z = pts[..., 0], pts[..., 2]
    drop = apply & (side * x > lateral) & (z >= z0) & (z < z0 + length)
    keep_n = N - drop.sum(dim=1, keepdim=True)
    drop &= keep_n >= max(1, N // 4)
    keep_n = N - drop.sum(dim=1, keepdim=True)
    # kept points first (in random order), then a random kept point for every removed one
    order = torch.argsort(torch.rand(B, N, generator=gen) + 2.0 * drop, dim=1)
    pick = (torch.rand(B, N, generator=gen) * keep_n).long().clamp(max=N - 1)
    source = torch.gather(order, 1, pick)
    copies = torch.gather(pts, 1, source[..., None].expand(B, N, 3))
    return torch.where(drop[..., None], copies, pts), drop


# roadside_shift's random region and shift, as fractions of the clouds' max distance (a car's
# 20 m clouds: points 2-4 m beside the reference path, over 4-12 m of depth, move 0.5-2 m out)
SHIFT_LATERAL = (0.1, 0.2)
SHIFT_DISTANCE = (0.025, 0.1)


def reference_lateral(z: torch.Tensor, dx: torch.Tensor, offset: torch.Tensor, yaw: torch.Tensor,
                      lookahead: float) -> torch.Tensor:
    """Lateral position (camera x) of the reference path at depth z, for clouds whose camera
    sits `offset` beside the reference and is turned by `yaw` (both (B,), as samples/offset
    and samples/yaw): x(z) = -offset - z·tan(yaw) + c·z², with c such that x(L) = Δx at the
    look-ahead L. A parabola: good near the camera, rough far into a tight bend."""
    o, t = offset[:, None], torch.tan(yaw)[:, None]
    c = (dx[:, None] + o + lookahead * t) / lookahead ** 2
    return -o - z * t + c * z * z


def roadside_shift(pts: torch.Tensor, dx: torch.Tensor, offset: torch.Tensor, yaw: torch.Tensor, prob: float,
                   max_distance: float, lookahead: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) camera-frame clouds (x right, z forward) where, with probability `prob` per
    cloud, one roadside is set back: every point farther than a lateral distance from the
    reference path on that side (`reference_lateral`), with z in a band [z0, z0 + length),
    moves outward along x by one distance. The lane (its markings lie within the lateral
    distance) and so the label stay; a net taught with it cannot read the lane from the kerb
    alone. Returns (clouds, moved mask (B, N))."""
    B = pts.shape[0]

    def uniform(lo_hi: tuple[float, float]) -> torch.Tensor:
        lo, hi = lo_hi
        return (lo + (hi - lo) * torch.rand(B, 1, generator=gen)) * max_distance

    apply = torch.rand(B, 1, generator=gen) < prob
    side = torch.where(torch.rand(B, 1, generator=gen) < 0.5, -1.0, 1.0)
    lateral, shift = uniform(SHIFT_LATERAL), uniform(SHIFT_DISTANCE)
    length, z0 = uniform(CUTOUT_LENGTH), uniform((0.0, 1.0 - CUTOUT_LENGTH[0]))
    x, z = pts[..., 0], pts[..., 2]
    rel = x - reference_lateral(z, dx, offset, yaw, lookahead)
    move = apply & (side * rel > lateral) & (z >= z0) & (z < z0 + length)
    out = pts.clone()
    out[..., 0] = torch.where(move, x + side * shift, x)
    return out, move


@dataclass
class ModelProfile:
    """A named PointNet architecture + training recipe (``cloudaug train --profile``)."""

    model: PointNetConfig
    train: TrainConfig
    note: str = ""


MODEL_PROFILES: dict[str, ModelProfile] = {
    "paper": ModelProfile(
        # LayerNorm in the shared MLP keeps it per point (critical-point pooling is exact);
        # BatchNorm in the head standardises the pooled features across the batch, without
        # which the 1024-d max over 4096 points stayed at the label mean on a 50-frame drive
        # (docs/results/model_speed.md)
        PointNetConfig(mlp=(64, 64, 64, 128, 1024), head=(512, 256), dropout=0.3, norm="layer", head_norm="batch"),
        TrainConfig(num_points=4096, epochs=40, batch_size=32, lr=1e-3, patience=6),
        "the paper's PointNet: 1024-d global feature, 4096 points, BatchNorm head",
    ),
    "fast": ModelProfile(
        # the BatchNorm head for the reason above: with a LayerNorm head the narrow net did not
        # learn on a 1:10-scale drive (offsets of +-0.2 m)
        # roadside shift: a town01 drive's nets read the lane from its kerbs; with it they kept
        # 0.883 of four generated towns instead of 0.807 (seed:1002, kerbs set back by parking
        # bays: 0.827 against 0.570), 0.959 of the built-in towns against 0.956
        # (docs/results/levers.md). The paper profile stays the paper's
        PointNetConfig(mlp=(64, 64, 64, 128, 256), head=(128, 64), dropout=0.0, norm="layer", head_norm="batch"),
        TrainConfig(num_points=1024, epochs=8, batch_size=32, lr=2e-3, patience=3, roadside_shift=0.5),
        "narrow PointNet for CPU runs: 256-d global feature, 1024 points, few epochs, BatchNorm head, roadside shift",
    ),
}


def get_model_profile(name: str) -> ModelProfile:
    """A copy of a model profile (safe to modify)."""
    if name not in MODEL_PROFILES:
        raise CloudaugError(f"unknown model profile {name!r} (choose from {', '.join(MODEL_PROFILES)})")
    p = MODEL_PROFILES[name]
    return ModelProfile(copy.deepcopy(p.model), copy.deepcopy(p.train), p.note)


@dataclass
class PointNetTrainResult:
    path: Path
    metrics: dict
    model: PointNet = field(repr=False)


# --------------------------------------------------------------------------- data

def unpack_batch(batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """(points (B, N, 3) float32, dx (B,) float32) from a collated dict or tuple batch."""
    if isinstance(batch, dict):
        pts, dx = batch["points"], batch["dx"]
    elif isinstance(batch, (tuple, list)):
        pts, dx = batch[0], batch[1]
    else:
        raise TypeError(f"dataset items must be dicts with 'points' and 'dx' or tuples (points, dx, ...), got {type(batch)}")
    pts = torch.as_tensor(pts).float()
    dx = torch.as_tensor(dx).float().reshape(-1)
    return pts, dx


def _pose_fields(batch: Any, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's samples/offset and samples/yaw; zeros for tuple batches, which carry neither."""
    if isinstance(batch, dict) and "offset" in batch and "yaw" in batch:
        return (torch.as_tensor(batch["offset"]).float().reshape(-1),
                torch.as_tensor(batch["yaw"]).float().reshape(-1))
    return torch.zeros(n), torch.zeros(n)


def subsample(points: torch.Tensor, n: int, gen: torch.Generator | None) -> torch.Tensor:
    """A random subset of n points per cloud (all points when the cloud has <= n)."""
    B, N, _ = points.shape
    if n >= N:
        return points
    idx = torch.rand(B, N, generator=gen).argsort(dim=1)[:, :n]
    return torch.gather(points, 1, idx.unsqueeze(-1).expand(B, n, 3))


LDS_BINS = 64          # histogram bins over the training labels' range
LDS_SIGMA_BINS = 2.0   # Gaussian smoothing of the histogram, in bins
LDS_MAX_WEIGHT = 10.0  # cap before the weights are normalised: a lone outlier label must not dominate


def label_balance_weights(dx: np.ndarray, beta: float, bins: int = LDS_BINS,
                          sigma_bins: float = LDS_SIGMA_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Loss weights against an imbalanced label distribution (Yang et al., "Delving into
    Deep Imbalanced Regression", ICML 2021: label distribution smoothing). The training
    labels' histogram, smoothed by a Gaussian kernel (the density a label's neighbours
    share), gives each label the weight density^-beta, capped at LDS_MAX_WEIGHT times the
    smallest and scaled so the weights average 1 over ``dx``. Returns the inner bin edges
    (for a bucketize of any label) and one weight per bin; labels outside the range fall in
    the end bins. beta = 0 gives all ones."""
    dx = np.asarray(dx, np.float64)
    dx = dx[np.isfinite(dx)]
    lo, hi = (float(dx.min()), float(dx.max())) if len(dx) else (0.0, 0.0)
    if beta == 0 or hi <= lo:
        return np.zeros(0), np.ones(1)
    edges = np.linspace(lo, hi, bins + 1)
    counts = np.histogram(dx, edges)[0].astype(np.float64)
    r = int(np.ceil(3 * sigma_bins))
    kernel = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_bins) ** 2)
    density = np.convolve(np.pad(counts, r), kernel / kernel.sum(), mode="valid")
    w = np.maximum(density, 1e-12) ** -float(beta)
    w = np.minimum(w, LDS_MAX_WEIGHT * w[counts > 0].min())
    w /= float((w * counts).sum() / counts.sum())
    return edges[1:-1], w


def _label_weigher(labels: np.ndarray | None, beta: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """label_balance_weights of the training labels, as a function of a batch's labels."""
    if labels is None:
        raise CloudaugError("label_balance needs the training labels, and this dataset is too large to scan "
                            "for them (use a cloudaug dataset, whose labels are read directly)")
    inner, w = (torch.as_tensor(a, dtype=torch.float32) for a in label_balance_weights(labels, beta))
    return lambda dx: w.to(dx.device)[torch.bucketize(dx, inner.to(dx.device))]


def _size(ds: Dataset) -> int:
    """len(ds): training reads map-style datasets (torch's Dataset type declares no __len__)."""
    if not isinstance(ds, Sized):
        raise TypeError(f"training needs a map-style Dataset with a length, got {type(ds).__name__}")
    return len(ds)


def input_stats(ds: Dataset, max_samples: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis mean and std (metres) of the points of up to max_samples evenly spread samples."""
    n = _size(ds)
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(int))
    pts = torch.cat([unpack_batch(ds[int(i)])[0].reshape(-1, 3) for i in idx])
    return pts.mean(0), pts.std(0)


def train_labels(ds: Dataset, max_items: int = 20000) -> np.ndarray | None:
    """The Δx labels of a training set: read from a CloudDataset's label arrays directly,
    or by iterating a (small) generic Dataset; None when too large to scan."""
    scal = getattr(ds, "_scalars", None)
    if isinstance(scal, dict) and "dx" in scal and hasattr(ds, "indices"):
        return np.asarray(scal["dx"])[np.asarray(ds.indices)]
    n = _size(ds)
    if n > max_items:
        return None
    return np.concatenate([unpack_batch(ds[i])[1].numpy() for i in range(n)])


def auto_out_scale(dx: np.ndarray | None, default: float) -> float:
    """a for a·tanh from the training labels: 1.2 x their largest |Δx|, rounded up to a
    step of half the leading decimal (4.68 -> 5.0, 0.468 -> 0.5, 0.0468 -> 0.05), so tanh
    never has to saturate to fit a label. Derived from the labels alone, with no floor, so
    a 1:10 robot's centimetre offsets get a bound in centimetres. ``default`` only when
    there are no (non-zero) labels to measure."""
    m = 0.0 if dx is None or len(dx) == 0 else 1.2 * float(np.nanmax(np.abs(dx)))
    if not math.isfinite(m) or m <= 0:
        return float(default)
    step = 0.5 * 10.0 ** math.floor(math.log10(m))
    return float(round(math.ceil(m / step - 1e-9) * step, 12))


def dataset_meta(path: str | Path) -> dict:
    """Config, config hash, camera and depth scale of a dataset on disk (``cloudaug.data``)."""
    from cloudaug.data import open_dataset  # noqa: PLC0415

    with open_dataset(path) as r:
        meta = r.meta
        try:  # the camera every sequence shares; none when they differ (Steerer then asks for one)
            Ks = np.asarray(r["sequences/K"], dtype=np.float64)
            sizes = np.asarray(r["sequences/image_size"])
            shared = len(Ks) > 0 and np.allclose(Ks, Ks[0]) and (sizes == sizes[0]).all()
            h, w = (int(x) for x in sizes[0])
            camera = Camera(Ks[0], w, h).to_dict() if shared else None
        except (KeyError, IndexError, CloudaugError):
            camera = None
    return {"config": meta.config, "config_hash": meta.config_hash, "camera": camera, "path": str(path),
            "depth_scale": meta.depth_scale_applied}


def open_splits(path: str | Path) -> tuple[Dataset, Dataset | None, Dataset | None, dict]:
    """CloudDatasets of a dataset's train/val/test splits (None when empty) and its metadata."""
    from cloudaug.data import CloudDataset  # noqa: PLC0415

    def split(name: str) -> Dataset | None:
        ds = CloudDataset(path, split=name)
        return ds if len(ds) > 0 else None

    train = split("train")
    if train is None:
        raise CloudaugError(f"{path}: dataset has no training samples")
    return train, split("val"), split("test"), dataset_meta(path)


def _train_sampler(ds: Dataset, seed: int):
    """Chunk-aware shuffling for on-disk datasets (each chunk decoded ~once per epoch)."""
    from cloudaug.data import ChunkedSplit, ChunkShuffleSampler  # noqa: PLC0415
    if isinstance(ds, ChunkedSplit):
        return ChunkShuffleSampler(ds, seed=seed)
    return None


# --------------------------------------------------------------------------- loop

def native_bf16(device: str) -> bool:
    """Whether `device` computes bf16 natively: a CPU with AVX-512-bf16 / AMX (oneDNN's
    check), a CUDA GPU that supports it. Elsewhere bf16 autocast is emulated, and slower than fp32."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if dev.type == "cpu":
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def _autocast(device: str, enabled: bool):
    dev = torch.device(device).type
    return torch.autocast(dev, dtype=torch.bfloat16, enabled=enabled)


@torch.no_grad()
def evaluate_pointnet(model: PointNet, loader: DataLoader, num_points: int, alpha: float, seed: int,
             device: str = "cpu", bf16: bool | None = None,
             weigh: Callable[[torch.Tensor], torch.Tensor] | None = None) -> dict:
    """MSE and MAE of Δx (m) and MAE of δ = atan(α Δx) (rad) over a loader, eval mode
    (bf16 autocast None = where native, as in training). With ``weigh`` (per-label loss
    weights, as training with label_balance uses them) the loss is the weighted mean of the
    squared errors; the MAEs stay plain."""
    bf16 = native_bf16(device) if bf16 is None else bf16
    was = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed)  # the same point subsets every epoch
    se = ae = ase = wsum = 0.0
    n = 0
    for batch in loader:
        pts, dx = unpack_batch(batch)
        pts = subsample(pts, num_points, gen).to(device)
        dx = dx.to(device)
        with _autocast(device, bf16):
            pred = model(pts)
        pred = pred.float()
        w = weigh(dx) if weigh is not None else torch.ones_like(dx)
        se += float((w * (pred - dx) ** 2).sum())
        wsum += float(w.sum())
        ae += float((pred - dx).abs().sum())
        ase += float((torch.atan(alpha * pred) - torch.atan(alpha * dx)).abs().sum())
        n += dx.numel()
    model.train(was)
    if n == 0:
        return {"loss": float("nan"), "mae_m": float("nan"), "mae_steer_rad": float("nan"), "n": 0}
    return {"loss": se / wsum, "mae_m": ae / n, "mae_steer_rad": ase / n, "n": n}


def _resolve_meta(meta: dict | None) -> tuple[dict, CloudsConfig, LabelsConfig]:
    meta = dict(meta or {})
    cfg_dict = meta.get("config")
    cfg = config_from_dict(cfg_dict) if cfg_dict else Config()
    meta["config"] = cfg.to_dict()
    return meta, cfg.clouds, cfg.labels


def override_schedule(tcfg, epochs: int | None, batch_size: int | None, lr: float | None) -> None:
    """Set the epochs, batch size and learning rate of a training config where given."""
    if epochs is not None:
        tcfg.epochs = int(epochs)
    if batch_size is not None:
        tcfg.batch_size = int(batch_size)
    if lr is not None:
        tcfg.lr = float(lr)


def resolve_profile(profile: str, seed: int = 0, epochs: int | None = None, batch_size: int | None = None,
                    lr: float | None = None, model_overrides: dict | None = None,
                    train_overrides: dict | None = None) -> tuple[PointNetConfig, TrainConfig]:
    """The network and training settings `train_pointnet` uses: the profile's, then the overrides."""
    prof = get_model_profile(profile)
    mcfg = dataclasses.replace(prof.model, **(model_overrides or {}))
    tcfg = dataclasses.replace(prof.train, seed=int(seed), **(train_overrides or {}))
    override_schedule(tcfg, epochs, batch_size, lr)
    return mcfg, tcfg


def train_pointnet(
    dataset: str | Path | Dataset,
    out: str | Path,
    *,
    profile: str = "fast",
    val: Dataset | None = None,
    test: Dataset | None = None,
    meta: dict | None = None,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    model_overrides: dict | None = None,
    train_overrides: dict | None = None,
    model_factory: Callable[[PointNetConfig], PointNet] | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
) -> PointNetTrainResult:
    """Train a PointNet on a dataset (path or torch Dataset) and write the best checkpoint to ``out``.

    With a path, the train/val/test splits and the dataset's config, config hash and
    camera come from ``cloudaug.data``. With a Dataset, pass ``val``/``test`` Datasets
    and ``meta={"config": Config.to_dict(), "config_hash": ..., "camera": Camera.to_dict()}``
    (defaults: paper config, no hash, no camera). Without a val split, early stopping and
    the best checkpoint follow the training loss. ``model_factory`` builds the net from
    its config instead of ``PointNet`` (benchmarks/bench_model.py trains the classic
    Conv1d PointNet through this same loop).
    """
    from tqdm import tqdm

    mcfg, tcfg = resolve_profile(profile, seed, epochs, batch_size, lr, model_overrides, train_overrides)
    if tcfg.epochs < 1 or tcfg.batch_size < 1 or tcfg.lr <= 0:
        raise CloudaugError("epochs and batch size must be >= 1 and the learning rate > 0")
    if not 0.0 <= tcfg.ema_decay < 1.0:
        raise CloudaugError(f"ema_decay must be in [0, 1), got {tcfg.ema_decay}")
    if tcfg.label_balance < 0:
        raise CloudaugError(f"label_balance must be >= 0, got {tcfg.label_balance}")

    if isinstance(dataset, (str, Path)):
        train_ds, val_ds, test_ds, file_meta = open_splits(dataset)
        meta = {**file_meta, **(meta or {})}
    else:
        train_ds, val_ds, test_ds = dataset, val, test
    meta, clouds_cfg, labels_cfg = _resolve_meta(meta)
    if "input_scale" not in (model_overrides or {}):
        mcfg.input_scale = 1.0 / float(clouds_cfg.max_depth)
    auto_scale = "out_scale" not in (model_overrides or {})
    labels = train_labels(train_ds) if auto_scale or tcfg.label_balance > 0 else None   # read once, used by both
    if auto_scale:
        mcfg.out_scale = auto_out_scale(labels, mcfg.out_scale)
    alpha = labels_cfg.resolved_alpha()
    device = tcfg.device
    weigh = _label_weigher(labels, tcfg.label_balance) if tcfg.label_balance > 0 else None
    bf16 = tcfg.bf16 = native_bf16(device) if tcfg.bf16 is None else bool(tcfg.bf16)   # the checkpoint says which
    say = log or (lambda s: None)

    if tcfg.threads:
        torch.set_num_threads(int(tcfg.threads))
    torch.manual_seed(tcfg.seed)
    np.random.seed(tcfg.seed % (2**32))
    model = model_factory(mcfg) if model_factory is not None else PointNet(mcfg, critical_points=tcfg.critical_points)
    mean, std = input_stats(train_ds)
    model.set_input_stats(mean, std)
    model = model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    ema = None
    if tcfg.ema_decay > 0:
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
        ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(tcfg.ema_decay), use_buffers=True)
    # the net validated, kept as best and saved: the average's copy of the PointNet with EMA
    kept: PointNet = cast(PointNet, ema.module) if ema is not None else model
    if _size(train_ds) < 2:
        raise CloudaugError("need at least 2 training samples")
    batch_stats = "batch" in (mcfg.norm, mcfg.head_norm)  # BatchNorm needs >= 2 samples per batch
    drop_last = _size(train_ds) > tcfg.batch_size and batch_stats
    bs = min(tcfg.batch_size, _size(train_ds))
    sampler = _train_sampler(train_ds, tcfg.seed)
    loader = DataLoader(train_ds, batch_size=bs, shuffle=sampler is None, sampler=sampler, drop_last=drop_last,
                        num_workers=tcfg.workers, generator=torch.Generator().manual_seed(tcfg.seed))
    eval_bs = max(bs, 64)
    val_loader = DataLoader(val_ds, batch_size=eval_bs, num_workers=tcfg.workers) if val_ds is not None else None
    sched = CosineSchedule(opt, tcfg.lr, tcfg.epochs * max(1, len(loader)), tcfg.min_lr_ratio)
    sub_gen = torch.Generator().manual_seed(tcfg.seed + 1)
    aug_gen = torch.Generator().manual_seed(tcfg.seed + 2)
    out = Path(out)

    def payload(state, metrics) -> dict:
        return {
            "kind": POINTNET_KIND,
            "format_version": FORMAT_VERSION,
            "cloudaug_version": __version__,
            "model_config": mcfg.to_dict(),
            "state_dict": state,
            "train_config": {**tcfg.to_dict(), "profile": profile},
            "num_points": int(tcfg.num_points),
            "dataset": {"path": meta.get("path"), "config_hash": meta.get("config_hash")},
            "config_hash": meta.get("config_hash"),
            "dataset_config": meta["config"],
            "clouds": dataclasses.asdict(clouds_cfg),
            "camera": meta.get("camera"),
            "depth_scale": float(meta.get("depth_scale", 1.0)),
            "alpha": float(alpha),
            "lookahead_m": float(labels_cfg.lookahead_m),
            "camera_ahead_m": float(labels_cfg.camera_ahead_m),
            "max_steer_rad": float(labels_cfg.max_steer_rad),
            "metrics": metrics,
        }

    def train_epoch(epoch: int) -> dict:
        if sampler is not None:
            sampler.set_epoch(epoch)
        model.train()                 # fit sets the kept net's mode; with EMA that is the average
        t0 = time.perf_counter()
        tot = 0.0
        seen = 0
        bar = tqdm(loader, desc=f"epoch {epoch}/{tcfg.epochs}", unit="batch", disable=not progress, leave=False)
        for batch in bar:
            pts, dx = unpack_batch(batch)
            if pts.shape[0] < 2 and batch_stats:
                continue
            pts = subsample(pts, tcfg.num_points, sub_gen)
            if tcfg.roadside_shift > 0:       # before mirroring: offset and yaw are the unmirrored sample's
                offset, yaw = _pose_fields(batch, len(dx))
                pts, _ = roadside_shift(pts, dx, offset, yaw, tcfg.roadside_shift, float(clouds_cfg.max_depth),
                                        float(labels_cfg.lookahead_m), aug_gen)
            if tcfg.mirror:
                flip = torch.rand(pts.shape[0], generator=aug_gen) < 0.5
                sign = torch.where(flip, -1.0, 1.0)
                pts = pts.clone()
                pts[..., 0] *= sign[:, None]
                dx = dx * sign
            if tcfg.side_cutout > 0:
                pts, _ = side_cutout(pts, tcfg.side_cutout, float(clouds_cfg.max_depth), aug_gen)
            if tcfg.scale_jitter > 0 or tcfg.depth_noise > 0:
                pts = depth_error_augment(pts, tcfg.scale_jitter, tcfg.depth_noise, aug_gen)
            pts, dx = pts.to(device), dx.to(device)
            sched.apply()
            with _autocast(device, bf16):
                pred = model(pts)
            se = (pred.float() - dx) ** 2
            loss = torch.mean(se if weigh is None else se * weigh(dx))
            if mcfg.feature_transform:
                loss = loss + tcfg.feature_transform_weight * model.regularizer()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            tot += float(loss.detach()) * dx.numel()
            seen += dx.numel()
            bar.set_postfix(loss=f"{tot / max(seen, 1):.4f}")
        bar.close()
        dt = time.perf_counter() - t0
        return {"train_loss": tot / max(seen, 1), "lr": sched.current, "seconds": dt,
                "samples_per_s": seen / dt if dt > 0 else float("nan")}

    def validate() -> dict:
        assert val_loader is not None                  # fit calls it only with a val split
        v = evaluate_pointnet(kept, val_loader, tcfg.num_points, alpha, tcfg.seed + 3, device, bf16, weigh)
        return {"val_loss": v["loss"], "val_mae_m": v["mae_m"], "val_mae_steer_rad": v["mae_steer_rad"]}

    def fmt(rec: dict) -> str:
        return (f"epoch {rec['epoch']}: train loss {rec['train_loss']:.4f}"
                + (f", val loss {rec['val_loss']:.4f}, val MAE {rec['val_mae_m']:.3f} m / "
                   f"{math.degrees(rec['val_mae_steer_rad']):.2f} deg" if "val_loss" in rec else "")
                + f", {rec['samples_per_s']:.1f} samples/s")

    def on_best(state: dict, history: list[dict]) -> None:
        save_checkpoint(out, payload(state, {"best_epoch": history[-1]["epoch"], "history": history, "partial": True}))

    say(f"train: profile {profile} ({MODEL_PROFILES[profile].note}); {_size(train_ds)} train / "
        f"{_size(val_ds) if val_ds is not None else 0} val samples, {tcfg.num_points} points, "
        f"batch {bs}, {tcfg.epochs} epochs, bf16 {'on' if bf16 else 'off'}, output bound ±{mcfg.out_scale:g} m"
        + (f", weight EMA {tcfg.ema_decay:g}" if ema is not None else "")
        + (f", label balance {tcfg.label_balance:g}" if weigh is not None else ""))
    res = fit(kept, tcfg.epochs, tcfg.patience, train_epoch, validate if val_loader is not None else None,
              on_best=on_best, log=say, fmt=fmt)
    best, history = res.best, res.history
    metrics = {
        "best_epoch": best["epoch"],
        "epochs_run": len(history),
        "stopped_early": len(history) < tcfg.epochs,
        "train_loss": best["train_loss"],
        "val_loss": best.get("val_loss"),
        "val_mae_m": best.get("val_mae_m"),
        "val_mae_steer_rad": best.get("val_mae_steer_rad"),
        "train_samples": _size(train_ds),
        "val_samples": _size(val_ds) if val_ds is not None else 0,
        "history": history,
    }
    if test_ds is not None:
        t = evaluate_pointnet(kept, DataLoader(test_ds, batch_size=eval_bs), tcfg.num_points, alpha, tcfg.seed + 4,
                              device, bf16)
        metrics.update(test_loss=t["loss"], test_mae_m=t["mae_m"], test_mae_steer_rad=t["mae_steer_rad"],
                       test_samples=t["n"])
    metrics = {k: v for k, v in metrics.items() if v is not None}
    save_checkpoint(out, payload(res.best_state, metrics))
    say(f"saved {out} (best epoch {best['epoch']})")
    kept.eval()
    return PointNetTrainResult(out, metrics, kept)


def load_pointnet(path: str | Path) -> tuple[PointNet, dict]:
    """Rebuild the PointNet of a checkpoint (eval mode) and return it with the checkpoint dict."""
    ckpt = load_checkpoint(path, POINTNET_KIND)
    return pointnet_from_checkpoint(ckpt), ckpt


def pointnet_from_checkpoint(ckpt: dict) -> PointNet:
    """The PointNet (eval mode) of a loaded ``cloudaug-pointnet`` checkpoint dict."""
    model = PointNet(PointNetConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval()
