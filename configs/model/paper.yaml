# The published BEV-Patch network (paper Sec. III-C, IV-B; docs/design.md §3.2).
# Schema: bevpf_core.config.model.ModelConfig.
# Mirrors bevpf_core.networks.model.paper_config(); a test keeps the two equal.
name: paper

# Ground encoder: frozen DINOv3 ConvNeXt-Tiny + UPerNet over 1/4…1/32, 512² image.
ground_backbone: convnext_tiny.dinov3_lvd1689m   # the tag sets the input normalisation; no download
ground_weights_path: null          # e.g. the local model.safetensors of timm/convnext_tiny.dinov3_lvd1689m
freeze_ground_backbone: true
ground_image_px: 512
ground_feature_stride: 4
ground_hidden_dim: 128

# BEV mapper (Lift-Splat with the depth image).
lift_upsample: 1                   # lift at feature resolution (128² points)
lift_min_depth_m: 0.1
lift_max_depth_m: 100.0

# BEV encoder: the paper's 3 residual blocks + UPerNet (authors' code: 2 residual + 3 attention blocks).
bev_cells: 224                     # 67.2 m at 0.3 m/px
bev_hidden_dim: 128
bev_residual_blocks: 3
bev_attention_blocks: 0
bev_attention_heads: 8

# Aerial encoder: ConvNeXt-Tiny + light decoder over 1/4, 1/8, 1/16, 768² crop → 192² features.
aerial_backbone: convnext_tiny.dinov3_lvd1689m
aerial_weights_path: null
freeze_aerial_backbone: true
aerial_crop_px: 768
aerial_proj_dims: [64, 64, 32]

# Matching.
feature_dim: 32
dropout: 0.1
score_normalization: valid_cells  # authors' code; the paper's Eq. 3 is grid_cells
score_memory_budget_mib: 256.0
