# Filter settings for the shipped checkpoint models/lite_demo.pt (see models/lite_demo.md).
# Only what differs from configs/filter/default.yaml (the paper's values) is set here.
#
# τ_s must match the scale of the network's scores: the paper's τ_s = 1.0 suits its network, but
# lite_demo learned an InfoNCE temperature of 0.048, and at τ_s = 1 its likelihood is nearly flat
# (ATE on the unseen demo route_06: 0.52 m at τ_s = 0.05).
tau_s: 0.05
