"""Training of BEV-Patch-Net: samples, negatives, augmentations, losses, metrics, checkpoints, the loop.

Usage::

    from bevpf_core.config import TrainingConfig
    from bevpf_core.networks import lite_config
    from bevpf_core.training import load_checkpoint, train

    result = train(lite_config(), TrainingConfig(epochs=3), "/tmp/demo_world", "runs/lite")
    net, info = load_checkpoint(result.weights, "cpu")
"""

from bevpf_core.training.checkpoint import (
    CheckpointError,
    CheckpointInfo,
    export_weights,
    git_revision,
    load_checkpoint,
    read_checkpoint,
    save_training_checkpoint,
)
from bevpf_core.training.losses import (
    BevPatchCriterion,
    LearnableTemperature,
    LossTerms,
    cell_cosine,
    distinctiveness_loss,
    distinctiveness_target,
    info_nce,
    pairwise_patch_scores,
    uncertainty_weighted,
)
from bevpf_core.training.metrics import RetrievalMetrics, auroc, candidate_ranks, recall_at_k, z_separation
from bevpf_core.training.negatives import (
    NegativeSamplingError,
    cross_batch_negative_mask,
    sample_negative_poses,
    sample_pose_offsets,
)
from bevpf_core.training.samples import (
    PoseSampleDataset,
    SampleBatch,
    TrainingSample,
    TrainingData,
    collate_samples,
    make_sample,
    prepare_ground,
)
from bevpf_core.training.trainer import TrainResult, evaluate, train, train_step

__all__ = [
    "BevPatchCriterion",
    "CheckpointError",
    "CheckpointInfo",
    "LearnableTemperature",
    "LossTerms",
    "NegativeSamplingError",
    "PoseSampleDataset",
    "RetrievalMetrics",
    "SampleBatch",
    "TrainResult",
    "TrainingSample",
    "TrainingData",
    "auroc",
    "candidate_ranks",
    "cell_cosine",
    "collate_samples",
    "cross_batch_negative_mask",
    "distinctiveness_loss",
    "distinctiveness_target",
    "evaluate",
    "export_weights",
    "git_revision",
    "info_nce",
    "load_checkpoint",
    "make_sample",
    "pairwise_patch_scores",
    "prepare_ground",
    "read_checkpoint",
    "recall_at_k",
    "sample_negative_poses",
    "sample_pose_offsets",
    "save_training_checkpoint",
    "train",
    "train_step",
    "uncertainty_weighted",
    "z_separation",
]
