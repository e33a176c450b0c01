# Per-method settings (docs/evaluation.md): for each method, config keys (dotted, as --set). `bevpf
# eval` applies them over the evaluation's config to that method's runs only (--method-set
# METHOD:KEY=VALUE overrides them); `bevpf run --method M` and `bevpf robustness` (bevpf) apply them
# under their --set. --method-config CFG reads another file of this folder.
#
# The retrieval particle filter weighs particles by the cosine of global descriptors, in [-1, 1]: a
# scale unrelated to the learned score the checkpoint's tau_s was fitted to (0.05 for lite_demo, far
# too sharp for cosines: the filter collapses and diverges). Its own tau_s was chosen by a sweep on
# the demo world's training routes only (docs/results/README.md, "Retrieval baseline").
retrieval:
  filter.tau_s: 3.0
