"""Measurements of the networks, not tests: peak memory of particle scoring, CPU latency of a config.

    .venv/bin/python tests/networks/measure_networks.py memory           # N = 128, 1024, 8192, paper size
    .venv/bin/python tests/networks/measure_networks.py latency lite     # forward latency per part

Run it as a script: the helpers it shares with the tests live in this folder's `conftest.py`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from conftest import peak_cpu_bytes, scoring_inputs  # this folder is on sys.path when run as a script


def measure_memory(counts: list[int], budget_mib: float, normalization: str) -> None:
    from bevpf_core.networks.scoring import score_poses

    print(
        f"score_poses working memory, paper size (224² BEV, D = 32, 192² F), {normalization}, budget {budget_mib} MiB"
    )
    for n in counts:
        inputs = scoring_inputs(n)  # 70 % of the cells valid
        start = time.perf_counter()
        with torch.inference_mode():
            kwargs = dict(inputs, normalization=normalization, memory_budget_bytes=budget_mib * 2**20)
            _, peak = peak_cpu_bytes(lambda kwargs=kwargs: score_poses(**kwargs))
        seconds = time.perf_counter() - start
        full = n * 32 * 224 * 224 * 4
        print(f"  N = {n:5d}: peak {peak / 2**20:8.1f} MiB   (all patches at once: {full / 2**30:6.2f} GiB)", end="")
        print(f"   {seconds:.1f} s")


def measure_latency(name: str, repeats: int, num_particles: int) -> None:
    from bevpf_core.networks import build_model, feature_transform

    net = build_model(name).eval()
    cfg = net.config
    gen = torch.Generator().manual_seed(0)
    side = cfg.ground_image_px
    rgb = torch.rand(1, 3, side, side, generator=gen)
    depth = 1.0 + 29.0 * torch.rand(1, side, side, generator=gen)
    K = torch.tensor([[side / 2, 0.0, side / 2 - 0.5], [0.0, side / 2, side / 2 - 0.5], [0.0, 0.0, 1.0]])[None]
    T = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]])[None]
    crop = torch.rand(1, 3, cfg.aerial_crop_px, cfg.aerial_crop_px, generator=gen)
    res = 0.3
    half = cfg.aerial_crop_px * res / 2
    T_feat = feature_transform(torch.tensor([[res, 0.0, -half], [0.0, -res, half], [0.0, 0.0, 1.0]]))
    poses = torch.cat(
        [3 * torch.randn(num_particles, 2, generator=gen), torch.rand(num_particles, 1, generator=gen)], -1
    )
    times: dict[str, list[float]] = {"encode_ground": [], "encode_aerial": [], "score": []}
    with torch.inference_mode():
        for i in range(repeats + 1):  # the first run warms up
            t0 = time.perf_counter()
            bev = net.encode_ground(rgb, depth, K, T, res)
            t1 = time.perf_counter()
            F = net.encode_aerial(crop)
            t2 = time.perf_counter()
            net.score(bev, F, poses, T_feat)
            t3 = time.perf_counter()
            if i:
                for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                    times[key].append(dt)
    params = sum(p.numel() for p in net.parameters()) / 1e6
    threads = torch.get_num_threads()
    print(f"'{name}' ({params:.1f} M params) on {threads} CPU threads, N = {num_particles}, median of {repeats}:")
    for key, values in times.items():
        print(f"  {key:14s} {1e3 * statistics.median(values):7.0f} ms")
    total = sum(statistics.median(v) for v in times.values())
    print(f"  {'frame total':14s} {1e3 * total:7.0f} ms")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    mem = sub.add_parser("memory")
    mem.add_argument("--counts", type=int, nargs="+", default=[128, 1024, 8192])
    mem.add_argument("--budget-mib", type=float, default=256.0)
    mem.add_argument("--normalization", choices=["valid_cells", "grid_cells"], default="grid_cells")
    lat = sub.add_parser("latency")
    lat.add_argument("model", choices=["lite", "paper"])
    lat.add_argument("--repeats", type=int, default=5)
    lat.add_argument("--particles", type=int, default=128)
    lat.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.what == "memory":
        measure_memory(args.counts, args.budget_mib, args.normalization)
    else:
        torch.set_num_threads(args.threads)
        measure_latency(args.model, args.repeats, args.particles)


if __name__ == "__main__":
    sys.exit(main())
