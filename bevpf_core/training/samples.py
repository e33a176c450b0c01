"""Training samples: an onboard frame, an aerial crop around a jittered centre, and the candidate poses.

A sample is everything one InfoNCE term needs: the ground image and depth resized to the network's
input (intrinsics rescaled), a north-up aerial crop at the sample's map resolution with its
`T_local_crop`, and `1 + N` candidate poses in map-local coordinates — row 0 the ground truth (the
positive), then N negatives inside the crop (`negatives.sample_negative_poses`).

`TrainingData` opens one or more datasets (`dataset.yaml`: maps and recordings with their source
configs, maps and splits; `bevpf_core.data.dataset`); `PoseSampleDataset` turns their frames into
samples for a `DataLoader`.
Frames are decoded on demand (≈ 3 ms each for the demo world's 256 × 192 JPEG + PNG frames), which
is far below the cost of a training step, so no cache is kept.

Randomness: each sample draws from its own `numpy.random.Generator` seeded with (seed, epoch, index),
so samples are reproducible in any worker process and resuming a run replays the same sequence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset as TorchDataset

from bevpf_core.config.model import ModelConfig
from bevpf_core.config.training import TrainingConfig
from bevpf_core.data.dataset import Dataset, DatasetError, load_dataset
from bevpf_core.data.frame import Log
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geometry.se2_np import wrap_angle
from bevpf_core.training.augment import color_jitter, crop_center_offset, depth_dropout, resampled_crop
from bevpf_core.training.negatives import NegativeSamplingError, sample_negative_poses

__all__ = [
    "PoseSampleDataset",
    "RouteFrames",
    "SampleBatch",
    "TrainingSample",
    "TrainingData",
    "collate_samples",
    "make_sample",
    "positive_inside_crop",
    "prepare_ground",
]


def prepare_ground(
    rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, size_px: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize an onboard RGB-D frame to the network's square input and rescale its intrinsics.

    The image is stretched to `size_px × size_px` (area averaging when shrinking, bilinear when
    enlarging), the depth resized with nearest-neighbour (no mixing across depth edges).

    Args:
        rgb: (H, W, 3) uint8.
        depth_m: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) intrinsics of `rgb`.
        size_px: side of the network input (`ModelConfig.ground_image_px`).

    Returns:
        rgb (S, S, 3) uint8, depth (S, S) float32, K (3, 3) float64 of the resized image.

    Convention: K's pixel centres are at integer coordinates, so `u' = (u + ½)·s − ½`:
    `f' = f·s`, `c' = (c + ½)·s − ½`, per axis.
    """
    height, width = rgb.shape[:2]
    if depth_m.shape != (height, width):
        raise ValueError(f"depth {depth_m.shape} and RGB {(height, width)} sizes differ")
    sx, sy = size_px / width, size_px / height
    if (width, height) != (size_px, size_px):
        interp = cv2.INTER_AREA if sx * sy < 1 else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (size_px, size_px), interpolation=interp)
        depth_m = cv2.resize(depth_m, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1] *= sy
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return np.ascontiguousarray(rgb), np.ascontiguousarray(depth_m, dtype=np.float32), K


@dataclass(frozen=True)
class TrainingSample:
    """One frame ready for the network (host arrays).

    Attributes:
        rgb: (S, S, 3) uint8 ground image at `ModelConfig.ground_image_px`.
        depth_m: (S, S) float32 metres, 0 = invalid.
        K: (3, 3) float64 intrinsics of `rgb`.
        T_robot_camera: (4, 4) float64 camera optical → robot.
        crop_rgb: (S_a, S_a, 3) uint8 north-up aerial crop.
        T_local_crop: (3, 3) float64 crop pixel (col, row) → map-local metres.
        res_m_per_px: metres per crop pixel, also the BEV cell size.
        poses_local: (1 + N, 3) float64 candidate poses (x, y, θ) in map-local metres / radians;
            row 0 is the positive (ground truth).
        map_index: which map of the `WorldData` the poses refer to.
        route_index, frame_index: where the frame came from.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_robot_camera: np.ndarray
    crop_rgb: np.ndarray
    T_local_crop: np.ndarray
    res_m_per_px: float
    poses_local: np.ndarray
    map_index: int = 0
    route_index: int = 0
    frame_index: int = 0


def make_sample(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    T_robot_camera: np.ndarray,
    gt_pose_utm: np.ndarray,
    geomap: GeoMap,
    *,
    model: ModelConfig,
    config: TrainingConfig,
    rng: np.random.Generator,
    augment: bool,
    map_index: int = 0,
    route_index: int = 0,
    frame_index: int = 0,
) -> TrainingSample:
    """Build one sample from a frame and its ground-truth pose.

    With `augment`: a map resolution drawn from `config.augment.map_res_range_m_per_px` (the crop is
    resampled to it and the BEV built at it), colour jitter on the ground image and the crop drawn
    independently, depth dropout. Always: the crop centre offset by up to
    `config.augment.crop_center_jitter_px` crop pixels per axis (so the positive is not always at the
    centre), and `config.negatives.count` negatives.

    Args:
        rgb, depth_m, K, T_robot_camera: the frame (`bevpf_core.data.Frame` fields).
        gt_pose_utm: (3,) float64 ground truth (easting, northing, θ).
        geomap: the orthophoto the pose refers to.
        model: input sizes (`ground_image_px`, `aerial_crop_px`).
        config: negatives and augmentation settings.
        rng: the sample's random generator.
        augment: apply the training augmentations.
        map_index, route_index, frame_index: bookkeeping copied into the sample.

    Returns:
        The sample.
    """
    aug = config.augment
    res = geomap.res_m_per_px
    if augment and aug.map_res_range_m_per_px is not None:
        res = float(rng.uniform(*aug.map_res_range_m_per_px))
    gt = np.asarray(gt_pose_utm, dtype=np.float64)
    positive = np.array([*geomap.utm_to_local(gt[:2]), wrap_angle(gt[2])])
    center = positive[:2] + crop_center_offset(aug.crop_center_jitter_px, res, rng)
    crop = resampled_crop(geomap, center, model.aerial_crop_px, res)
    negatives = sample_negative_poses(
        positive,
        config.negatives.count,
        T_crop_local=crop.T_crop_local,
        crop_size_px=model.aerial_crop_px,
        config=config.negatives,
        rng=rng,
        crop_valid=crop.valid,
    )
    ground_rgb, ground_depth, K_s = prepare_ground(rgb, depth_m, K, model.ground_image_px)
    crop_rgb = crop.image
    if augment:
        ground_rgb = color_jitter(ground_rgb, aug.color_jitter, rng)
        crop_rgb = color_jitter(crop_rgb, aug.color_jitter, rng)
        ground_depth = depth_dropout(ground_depth, aug.depth_dropout, rng)
    return TrainingSample(
        rgb=ground_rgb,
        depth_m=ground_depth,
        K=K_s,
        T_robot_camera=np.asarray(T_robot_camera, dtype=np.float64),
        crop_rgb=crop_rgb,
        T_local_crop=crop.T_local_crop,
        res_m_per_px=crop.res_m_per_px,
        poses_local=np.concatenate([positive[None], negatives], axis=0),
        map_index=map_index,
        route_index=route_index,
        frame_index=frame_index,
    )


@dataclass
class SampleBatch:
    """B collated samples as tensors (images stay uint8 until they reach the device).

    Attributes:
        rgb: (B, 3, S, S) uint8.
        depth_m: (B, S, S) float32.
        K: (B, 3, 3) float32.
        T_robot_camera: (B, 4, 4) float32.
        crop_rgb: (B, 3, S_a, S_a) uint8.
        T_local_crop: (B, 3, 3) float64.
        res_m_per_px: (B,) float32.
        poses_local: (B, 1 + N, 3) float32, row 0 the positive.
        map_index, route_index, frame_index: (B,) int64.
    """

    rgb: Tensor
    depth_m: Tensor
    K: Tensor
    T_robot_camera: Tensor
    crop_rgb: Tensor
    T_local_crop: Tensor
    res_m_per_px: Tensor
    poses_local: Tensor
    map_index: Tensor
    route_index: Tensor
    frame_index: Tensor

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    def to(self, device: torch.device | str) -> SampleBatch:
        """A copy on `device` (non-blocking from pinned memory)."""
        return SampleBatch(**{k: v.to(device, non_blocking=True) for k, v in vars(self).items()})

    def pin_memory(self) -> SampleBatch:
        return SampleBatch(**{k: v.pin_memory() for k, v in vars(self).items()})

    def ground_image(self) -> Tensor:
        """(B, 3, S, S) float RGB in [0, 1]."""
        return self.rgb.float() / 255.0

    def aerial_image(self) -> Tensor:
        """(B, 3, S_a, S_a) float RGB in [0, 1]."""
        return self.crop_rgb.float() / 255.0


def collate_samples(samples: list[TrainingSample]) -> SampleBatch:
    """Stack samples into a `SampleBatch` (all must share image sizes and the number of poses)."""

    def stack(name: str, dtype: torch.dtype) -> Tensor:
        return torch.as_tensor(np.stack([getattr(s, name) for s in samples]), dtype=dtype)

    return SampleBatch(
        rgb=stack("rgb", torch.uint8).permute(0, 3, 1, 2).contiguous(),
        depth_m=stack("depth_m", torch.float32),
        K=stack("K", torch.float32),
        T_robot_camera=stack("T_robot_camera", torch.float32),
        crop_rgb=stack("crop_rgb", torch.uint8).permute(0, 3, 1, 2).contiguous(),
        T_local_crop=stack("T_local_crop", torch.float64),
        res_m_per_px=torch.tensor([s.res_m_per_px for s in samples], dtype=torch.float32),
        poses_local=stack("poses_local", torch.float32),
        map_index=torch.tensor([s.map_index for s in samples], dtype=torch.int64),
        route_index=torch.tensor([s.route_index for s in samples], dtype=torch.int64),
        frame_index=torch.tensor([s.frame_index for s in samples], dtype=torch.int64),
    )


# ----------------------------------------------------------------------------------------- the data


@dataclass(frozen=True)
class RouteFrames:
    """One recording's log and the frames of it that can be trained on.

    Attributes:
        name: the recording's name (prefixed with its dataset's name when several datasets are read).
        split: its split (`train`, `seen_test`, `unseen_test`, …).
        log: the opened recording.
        map_index: index of its orthophoto in `TrainingData.maps`.
        frames: (M,) int64 indices of frames inside its frame range with a ground-truth pose on the map.
    """

    name: str
    split: str
    log: Log
    map_index: int
    frames: np.ndarray


class TrainingData:
    """The orthophotos and recordings of one or more datasets (`bevpf_core.data.dataset`), opened for training.

    Args:
        maps: the orthophotos.
        routes: the recordings, each referring to one of `maps`.
        source: where the data came from (for messages).
    """

    def __init__(self, maps: list[GeoMap], routes: list[RouteFrames], source: str = "") -> None:
        self.maps = maps
        self.routes = routes
        self.source = source

    @classmethod
    def open(
        cls,
        datasets: Sequence[Path | str | Dataset] | Path | str | Dataset,
        sources_dir: Path | None = None,
        *,
        splits: Sequence[str] | None = None,
    ) -> TrainingData:
        """Open datasets: their maps (one `GeoMap` per map a recording uses) and recordings.

        Args:
            datasets: dataset manifests (`dataset.yaml` or its folder) or loaded `Dataset`s; recordings
                of several datasets are named `<dataset>/<recording>`.
            sources_dir: the folder of named source configs (`configs/sources/`).
            splits: the splits to open (default: all); each must have recordings in some dataset.

        Raises:
            DatasetError: a bad manifest; a recording that does not open (topic missing, …), has no
                ground truth, or has no ground-truth pose on its map inside its range; a split
                without recordings. Every recording is checked and all problems are reported at once.
        """
        items = [datasets] if isinstance(datasets, (str, Path, Dataset)) else list(datasets)
        loaded = [d if isinstance(d, Dataset) else load_dataset(d) for d in items]
        if not loaded:
            raise DatasetError("no dataset given")
        prefix = len(loaded) > 1
        maps: list[GeoMap] = []
        routes: list[RouteFrames] = []
        problems: list[str] = []
        for dataset in loaded:
            chosen = [r for r in dataset.recordings if splits is None or r.split in splits]
            try:
                opened = dataset.open_maps(list(dict.fromkeys(r.map for r in chosen)))
            except DatasetError as exc:
                problems.append(str(exc))
                continue
            index = {}
            for key, geomap in opened.items():
                index[key] = len(maps)
                maps.append(geomap)
            for rec in chosen:
                try:
                    log = dataset.open_recording(rec, sources_dir)
                except DatasetError as exc:
                    problems.append(str(exc))
                    continue
                try:
                    frames = dataset.usable_frames(rec, log, opened[rec.map])
                except DatasetError as exc:
                    _close(log)
                    problems.append(str(exc))
                    continue
                name = f"{dataset.name}/{rec.name}" if prefix else rec.name
                routes.append(RouteFrames(name, rec.split, log, index[rec.map], frames))
        if splits is not None:
            present = {r.split for d in loaded for r in d.recordings}
            for split in splits:
                if split not in present:
                    problems.append(
                        f"{', '.join(str(d.path) for d in loaded)}: split {split!r} has no recordings "
                        f"(splits present: {', '.join(sorted(present)) or 'none'})"
                    )
        if problems:
            for r in routes:
                _close(r.log)
            raise DatasetError("\n".join(problems))
        return cls(maps, routes, ", ".join(str(d.path) for d in loaded))

    def splits(self) -> list[str]:
        """The splits present, in manifest order."""
        return list(dict.fromkeys(r.split for r in self.routes))

    def frames(self, split: str, stride: int = 1) -> list[tuple[int, int]]:
        """`(route_index, frame_index)` of every `stride`-th usable frame of the routes in `split`."""
        return [
            (i, int(f)) for i, r in enumerate(self.routes) if r.split == split for f in r.frames[::stride]
        ]

    def evenly_spaced(self, split: str, max_frames: int) -> list[tuple[int, int]]:
        """At most `max_frames` frames of `split`, evenly spaced over its routes' usable frames."""
        items = self.frames(split)
        if len(items) <= max_frames:
            return items
        pick = np.linspace(0, len(items) - 1, max_frames).round().astype(np.int64)
        return [items[i] for i in pick]

    def close(self) -> None:
        for r in self.routes:
            _close(r.log)


def _close(log: Log) -> None:
    close = getattr(log, "close", None)
    if close is not None:
        close()


class PoseSampleDataset(TorchDataset):
    """Samples of chosen frames of a `TrainingData`, for a `DataLoader` with `collate_samples`.

    Args:
        data: the opened datasets.
        items: `(route_index, frame_index)` pairs.
        model: the network's input sizes.
        config: negatives and augmentations.
        augment: training augmentations on (validation: off).
        seed: base seed; sample i of epoch e draws from `default_rng([seed, e, i])`.
    """

    def __init__(
        self,
        data: TrainingData,
        items: list[tuple[int, int]],
        *,
        model: ModelConfig,
        config: TrainingConfig,
        augment: bool,
        seed: int,
    ) -> None:
        if not items:
            raise ValueError(f"{data.source}: no frames to sample")
        self.data = data
        self.items = list(items)
        self.model = model
        self.config = config
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw epoch `epoch`'s augmentations and negatives (validation: call never; they stay fixed)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> TrainingSample:
        route_index, frame_index = self.items[index]
        route = self.data.routes[route_index]
        frame = route.log[frame_index]
        try:
            return make_sample(
                frame.rgb,
                frame.depth_m,
                frame.K,
                frame.T_robot_camera,
                frame.gt_pose_utm,
                self.data.maps[route.map_index],
                model=self.model,
                config=self.config,
                rng=np.random.default_rng([self.seed, self.epoch, int(index)]),
                augment=self.augment,
                map_index=route.map_index,
                route_index=route_index,
                frame_index=frame_index,
            )
        except NegativeSamplingError as exc:  # name the frame: a crop near the map's edge, most likely
            raise NegativeSamplingError(f"{route.log.metadata.get('path', route.name)} frame {frame_index}: {exc}") from exc


def positive_inside_crop(sample: TrainingSample, crop_size_px: int) -> bool:
    """Whether the sample's positive position falls inside its crop (a sanity check for tests and tools)."""
    T_crop_local = np.linalg.inv(sample.T_local_crop)
    cr = T_crop_local[:2, :2] @ sample.poses_local[0, :2] + T_crop_local[:2, 2]
    return bool(np.all((cr >= 0) & (cr <= crop_size_px)))

