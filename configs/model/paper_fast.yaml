# The published sizes with cheaper choices (ours; the paper's text for the BEV encoder and the weight MLP):
# lifting at feature resolution with a 1×1 weight MLP, 3 residual blocks without attention, a 4-level
# UPerNet, adaptive pooling. What `paper` was before it matched the authors' code (and what `paper`
# checkpoints saved before then hold). docs/results/bench/modules_paper.md times it against `paper`.
# Schema: bevpf_core.config.model.ModelConfig.
# Mirrors bevpf_core.networks.model.paper_fast_config(); a test keeps the two equal.
name: paper_fast

# Ground encoder: as `paper`.
ground_backbone: convnext_tiny.dinov3_lvd1689m
ground_weights_path: null
freeze_ground_backbone: true
ground_image_px: 512
ground_feature_stride: 4
ground_hidden_dim: 128

# BEV mapper.
lift_upsample: 1                   # lift at feature resolution (128² points; `paper`: 512²)
lift_weight_net: mlp               # paper text: a two-layer MLP (1×1 convs); `paper`: conv3x3
lift_min_depth_m: 0.1
lift_max_depth_m: 100.0

# BEV encoder: the paper text's 3 residual blocks + UPerNet over 224², 112², 56², 28².
bev_cells: 224
bev_hidden_dim: 128
bev_residual_blocks: 3
bev_attention_blocks: 0
bev_attention_heads: 8
bev_positional_encoding: true      # no effect without attention blocks
upernet_pooling: adaptive

# Aerial encoder: as `paper`.
aerial_backbone: convnext_tiny.dinov3_lvd1689m
aerial_weights_path: null
freeze_aerial_backbone: true
aerial_crop_px: 768
aerial_proj_dims: [64, 64, 32]

# Matching.
feature_dim: 32
dropout: 0.1
score_normalization: valid_cells
score_memory_budget_mib: 256.0
