"""`make demo` until the console lands: the particle filter on the simulated 2-D landmark world.

Runs the filter with the default config (configs/filter/default.yaml) on five seeded 1 km
trajectories with drifting wheel odometry and prints its error against dead reckoning. The console
issue replaces this with the web console on the demo world.
"""

from __future__ import annotations

import argparse
import sys

import torch

from app.paths import config_file
from bevpf_core.config import FilterConfig, load_section
from bevpf_core.filter.simulation import run_simulation


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="number of seeded runs (default 5)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)

    filter_config = load_section(config_file("filter"), FilterConfig)
    print(f"particle filter (N = {filter_config.num_particles}) vs dead reckoning on a simulated "
          f"landmark world, device {args.device}\n")
    print(f"{'seed':>4} {'distance m':>11} {'filter ATE m':>13} {'dead reckoning ATE m':>21} "
          f"{'ratio':>7} {'ms/step':>8}")
    for seed in range(args.seeds):
        r = run_simulation(seed, filter_config=filter_config, device=args.device)
        ratio = r.dead_reckoning_ate_m / max(r.filter_ate_m, 1e-9)
        print(f"{seed:>4} {r.distance_m:>11.0f} {r.filter_ate_m:>13.2f} {r.dead_reckoning_ate_m:>21.1f} "
              f"{ratio:>6.0f}x {r.ms_per_step:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
