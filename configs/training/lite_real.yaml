# Training of models/lite_real.pt: the `lite` network, started from models/lite_demo.pt (--init-from),
# on ground views draped on several real orthophotos (bevpf world drape), on CPUs. See models/lite_real.md.
# Schema: bevpf_core.config.training.TrainingConfig. As configs/training/lite.yaml except where marked
# "lite_real:"; "lite:" marks lite's own differences from default.yaml (the published recipe).
epochs: 3                     # lite_real: 3 × 400 steps ≈ 45 min on 2 CPU cores
max_steps_per_epoch: 400       # lite_real
batch_size: 4
frame_stride: 1
lr: 5.0e-4                    # lite_real: half of lite's from-scratch rate (the weights start trained)
weight_decay: 1.0e-3
backbone_lr_scale: 1.0        # lite: the backbones start from random weights, so they learn at the full rate
temperature_lr_scale: 0.1
schedule: cosine
warmup_steps: 50              # lite_real
grad_clip_norm: 1.0
amp: auto
num_workers: 1
log_every_steps: 10
checkpoint_every_steps: 200   # lite: epochs are long on a CPU; keep a recent last.pt for --resume
export_half: true
seed: 0

negatives:
  count: 63
  min_dist_m: 5.0
  max_dist_m: 100.0
  max_yaw_rad: 1.5707963267948966
  radial_power: 0.3
  crop_margin_px: 24          # lite: 384-px crop (authors: 50 of 768)
  cross_batch: true
  cross_batch_min_dist_m: 5.0

loss:
  temperature_init: 0.05
  temperature_min: 0.01
  uncertainty_weighting: true
  distinct_weight: 1.0
  distinct_pos_coeff: 10.0
  distinct_margin_coeff: 2.0

augment:
  color_jitter: 1.0
  depth_dropout: 0.2
  map_res_range_m_per_px: [0.15, 0.45]
  crop_center_jitter_px: 48.0   # lite: 192-px half crop minus the 128-cell BEV's reach (≈ 143 px)

validation:
  splits: [seen_test, unseen_test]
  max_frames_per_split: 120    # lite_real: validation of 5 datasets × 2 splits stays ~2 min
  every_epochs: 1
  batch_size: 8
  seed: 1234
  best_metric: null            # ship the last epoch (the held-out splits are test routes)
