# Particle filter defaults: the values published with BEV-Patch-PF (see docs/design.md §3.1).
# "paper" = the paper (Lee et al., Sec. III-B); "code" = the authors' released code (MIT).
# Angles in radians, distances in metres.

num_particles: 128              # paper and code: N = 128
init_sigma_xy_m: 3.0            # code: Gaussian init (3 m, 3 m, 10°) around the given pose
init_sigma_yaw_rad: 0.17453293  # code: 10° in radians

motion_noise: paper             # paper: σ = 10 % of the measured motion per axis
                                # authors: frac · |u| · (1 + CV of the last 5 motions), from the code
motion_noise_frac: [0.1, 0.1, 0.1]      # paper: 10 % per axis (x, y, θ). The code's run_pf.yaml uses
                                        # action_gain [1, 1, 1] with 'authors': set both to reproduce it
motion_noise_floor: [0.01, 0.01, 0.002] # ours: keeps a stationary robot's cloud from collapsing
motion_cv_window: 5             # code: CV over the last 5 motions ("authors" variant only)

tau_s: 1.0                      # paper and code: log p = α(σ) · s / τ_s with τ_s = 1.0
use_uncertainty: true           # paper: the uncertainty flattens unreliable observations
tau_alpha: 0.3                  # code: α = 1 / (1 + (σ²/τ_α)^γ), τ_α = 0.3
gamma: 2.0                      # code: γ = 2.0
sigma_ema_rate: 0.2             # code: σ² smoothed by an EMA with rate 0.2 …
sigma_ema_init: 1.0             # code: … starting at 1.0

ess_threshold_frac: 0.3         # code: low-variance resampling when ESS < 0.3 N
resample_jitter: [0.1, 0.1, 0.1] # code: jitter (0.1 m, 0.1 m, 0.1 rad) after resampling
