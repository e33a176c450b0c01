# A BEV-Patch network for two CPU cores, trainable from scratch. Schema: bevpf_core.config.model.ModelConfig.
# Mirrors bevpf_core.networks.model.lite_config(); a test keeps the two equal.
name: lite

# Ground encoder: trainable ConvNeXt-Atto + UPerNet, 256² image.
ground_backbone: convnext_atto
ground_weights_path: null
freeze_ground_backbone: false
ground_image_px: 256
ground_feature_stride: 4
ground_hidden_dim: 32

# BEV mapper: features upsampled ×2 before lifting (128² points for a 128² grid).
lift_upsample: 2
lift_weight_net: mlp
lift_min_depth_m: 0.1
lift_max_depth_m: 100.0

# BEV encoder.
bev_cells: 128                     # 38.4 m at 0.3 m/px
bev_hidden_dim: 32
bev_residual_blocks: 3
bev_attention_blocks: 0
bev_attention_heads: 8
bev_positional_encoding: true      # no effect without attention blocks
upernet_pooling: adaptive

# Aerial encoder: trainable ConvNeXt-Atto, 384² crop (115 m at 0.3 m/px) → 96² features.
aerial_backbone: convnext_atto
aerial_weights_path: null
freeze_aerial_backbone: false
aerial_crop_px: 384
aerial_proj_dims: [32, 32, 16]

# Matching.
feature_dim: 16
dropout: 0.1
score_normalization: valid_cells
score_memory_budget_mib: 256.0
