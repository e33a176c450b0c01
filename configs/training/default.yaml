# The published training recipe (paper Sec. IV-B; the authors' released code where the paper is silent).
# Schema: bevpf_core.config.training.TrainingConfig; a test keeps this file equal to the schema defaults.
# Distances in metres, angles in radians, pixel counts in crop pixels.
epochs: 20
max_steps_per_epoch: null
batch_size: 4                 # paper: 4 per GPU
frame_stride: 1
lr: 1.0e-4                    # paper: AdamW 1e-4
weight_decay: 1.0e-3          # paper: 1e-3
backbone_lr_scale: 0.1        # code: trainable backbone weights at lr / 10
temperature_lr_scale: 0.1     # code: temperature at lr / 10, no weight decay
schedule: cosine              # code: cosine with warm-up
warmup_steps: 100
grad_clip_norm: 1.0           # code: 1.0
amp: auto                     # bf16 (or fp16 + scaler) on CUDA, off on the CPU
num_workers: 1
log_every_steps: 10
checkpoint_every_steps: null
export_half: true
seed: 0

negatives:
  count: 63                   # paper: 63 negatives per positive
  min_dist_m: 5.0             # paper: 5-100 m
  max_dist_m: 100.0
  max_yaw_rad: 1.5707963267948966   # paper: ±90°
  radial_power: 0.3           # code: distance CDF d^0.3 (more near misses than area-uniform)
  crop_margin_px: 50          # code: 50 px inside the 768-px crop
  cross_batch: true           # code: other samples' positives are negatives too
  cross_batch_min_dist_m: 5.0

loss:
  temperature_init: 0.05      # paper: learnable, init 0.05, min 0.01
  temperature_min: 0.01
  uncertainty_weighting: true # code: exp(-u)·NCE + u, u = log σ²
  distinct_weight: 1.0        # paper: λ_d = 1
  distinct_pos_coeff: 10.0    # paper: c_p = 10
  distinct_margin_coeff: 2.0  # paper: c_m = 2

augment:
  color_jitter: 1.0           # code: brightness/contrast ±0.2, saturation ±0.5, hue ±0.1
  depth_dropout: 0.2          # code: 0.2
  map_res_range_m_per_px: [0.15, 0.45]   # paper: map-resolution jitter 0.15-0.45 m/px
  crop_center_jitter_px: 160.0           # code: 50 m at 0.3 m/px

validation:
  splits: [seen_test, unseen_test]
  max_frames_per_split: 200
  every_epochs: 1
  batch_size: 8
  seed: 1234
  best_metric: null            # ship the last epoch (the held-out splits are test routes)
