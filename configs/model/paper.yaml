# The published BEV-Patch network, exactly as the authors' code builds it (github.com/ut-amrl/bev-patch-pf,
# src/model; sizes: paper Sec. III-C, IV-B; docs/design.md §3.2). Where the paper's text differs (3 residual
# blocks, a two-layer weight MLP), configs/model/paper_fast.yaml follows the text.
# Schema: bevpf_core.config.model.ModelConfig.
# Mirrors bevpf_core.networks.model.paper_config(); a test keeps the two equal.
name: paper

# Ground encoder: frozen DINOv3 ConvNeXt-Tiny + UPerNet over 1/4…1/32, 512² image (paper Sec. IV-B).
ground_backbone: convnext_tiny.dinov3_lvd1689m   # the tag sets the input normalisation; no download
ground_weights_path: null          # e.g. the local model.safetensors of timm/convnext_tiny.dinov3_lvd1689m
freeze_ground_backbone: true
ground_image_px: 512
ground_feature_stride: 4
ground_hidden_dim: 128             # authors' code: gnd_hidden_dim

# BEV mapper (Lift-Splat with the depth image, paper Sec. III-C).
lift_upsample: 4                   # authors' code: features upsampled to the 512² depth image (512² points)
lift_weight_net: conv3x3           # authors' code: 3×3 conv + GroupNorm + SiLU + 1×1 conv, learnt temperature
lift_min_depth_m: 0.1
lift_max_depth_m: 100.0            # authors' code: depth / 100 into the weight net

# BEV encoder (authors' code): 2 residual blocks (224² → 56²), 3 self-attention blocks at 56² with 2-D
# positional encoding, UPerNet over 224², 112², 56².
bev_cells: 224                     # 67.2 m at 0.3 m/px (paper Sec. IV-B)
bev_hidden_dim: 128                # authors' code: = gnd_hidden_dim
bev_residual_blocks: 2
bev_attention_blocks: 3
bev_attention_heads: 8
bev_positional_encoding: true
upernet_pooling: strided           # authors' code: fixed-stride pooling windows in both UPerNets

# Aerial encoder: ConvNeXt-Tiny + light decoder over 1/4, 1/8, 1/16, 768² crop → 192² features.
aerial_backbone: convnext_tiny.dinov3_lvd1689m
aerial_weights_path: null
freeze_aerial_backbone: true       # authors' code
aerial_crop_px: 768
aerial_proj_dims: [64, 64, 32]     # authors' code: aer_hidden_dims

# Matching.
feature_dim: 32                    # paper Sec. IV-B, authors' code: out_dim
dropout: 0.1                       # authors' code
score_normalization: valid_cells  # authors' code; the paper's Eq. 3 is grid_cells
score_memory_budget_mib: 256.0    # ours
