"""The visual side on this machine: PhysNeRF rays per second, seconds per ground-truth
image, and the wall time of initial-state estimation.

    .venv/bin/python benchmarks/bench_render.py [--repeats 3] [--skip-paper]

PhysNeRF: untrained weights (they cost what trained ones cost) at the preset's widths
and samples, rendering a Cuboid of particles (768 at the ``small`` radius 0.05 m, 6144
at the ``paper`` radius 0.025 m) through rays that all cross the fluid's box. The
baseline is the same renderer with the plain torch ball query (all distances, then
``topk``); liphys's default uses the fused cell-list radius search and one sort. The
ball query alone is timed too, on the coarse pass's sample points.

Ground truth: splashsurf (recommended settings) then Mitsuba per image, for
``scalar_rgb`` and (when Debian's libllvm19 is installed) ``llvm_ad_rgb``.
Initial state: the ``small`` preset on one rendered frame of the Cuboid (10 views).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from liphys.cameras import camera_rays, ray_box
from liphys.models.physnerf import PhysNeRF, ball_query
from liphys.presets import get_visual_preset
from liphys.render.video import rig_for
from liphys.scenes.bodies import Cuboid
from liphys.stages.renderer import model_config


def cuboid(radius: float) -> np.ndarray:
    return (Cuboid().sample(radius) + [0.0, 1.2, 0.0]).astype(np.float32)


def _timed(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def fluid_rays(x: np.ndarray, n: int, seed: int = 0):
    """``n`` rays from a hemisphere camera through the fluid's box."""
    lo, hi = x.min(0) - 0.1, x.max(0) + 0.1
    cams, intr = rig_for((lo, hi), get_visual_preset("small"), seed)
    o, d = camera_rays(torch.from_numpy(cams[0]).float(), intr)
    near, far, hit = ray_box(o, d, lo, hi)
    idx = torch.nonzero(hit).squeeze(1)
    idx = idx[torch.randperm(len(idx), generator=torch.Generator().manual_seed(seed))[:n]]
    return o[idx], d[idx], near[idx], far[idx]


def bench_physnerf(name: str, radius: float, n_rays: int, repeats: int) -> list[tuple]:
    preset = get_visual_preset(name)
    x = torch.from_numpy(cuboid(radius))
    o, d, near, far = fluid_rays(x.numpy(), n_rays)
    bg = torch.ones(3)
    torch.manual_seed(0)
    model = PhysNeRF(model_config(preset, radius))
    t = near[:, None] + (far - near)[:, None] * torch.linspace(0, 1, preset.n_coarse)
    pts = (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3)  # the coarse samples
    rs = preset.radius_scale * radius
    rows = []
    res = {}
    for query in ("plain", "fused"):
        with torch.no_grad():
            fwd = _timed(lambda q=query: model(o, d, near, far, x, bg, query=q), repeats)
        p = x.clone().requires_grad_(True)

        def step(q=query, p=p):
            out = model(o, d, near, far, p, bg, perturb=True, query=q)
            (out["rgb"].sum() + out["rgb_coarse"].sum()).backward()

        both = _timed(step, repeats)
        bq = _timed(lambda q=query: ball_query(pts, x, rs, preset.n_neighbours, q), repeats)
        res[query] = (fwd, both, bq)
    for label, k in (("forward", 0), ("forward+backward", 1)):
        base, ours = res["plain"][k], res["fused"][k]
        rows.append(
            (
                f"PhysNeRF {name} {label}",
                f"{n_rays / base:.0f} rays/s",
                f"{n_rays / ours:.0f} rays/s",
                f"{base / ours:.2f}x",
            )
        )
    base, ours = res["plain"][2], res["fused"][2]
    rows.append(
        (
            f"ball query {name} ({len(pts)} points, {len(x)} particles)",
            f"{base * 1e3:.1f} ms",
            f"{ours * 1e3:.1f} ms",
            f"{base / ours:.2f}x",
        )
    )
    return rows


def bench_images(name: str, radius: float, repeats: int) -> list[tuple]:
    from liphys.render.pbr import reconstruct_surface, render_views

    preset = get_visual_preset(name)
    x = cuboid(radius)
    t_surf = _timed(lambda: reconstruct_surface(x, radius), repeats)
    v, f, n = reconstruct_surface(x, radius)
    cams, intr = rig_for((x.min(0) - 0.2, x.max(0) + 0.2), preset, 0)
    rows = [(f"splashsurf surface {name} ({len(x)} particles)", "", f"{t_surf:.3f} s", "")]
    times = {}
    for variant in ("scalar_rgb", "llvm_ad_rgb"):
        try:
            times[variant] = _timed(
                lambda var=variant: render_views(v, f, n, cams[:1], intr, preset.spp, variant=var),
                repeats,
            )
        except Exception as e:  # noqa: BLE001 - report a missing LLVM, go on
            print(f"  {variant}: not available ({e})")
    base = times.get("scalar_rgb")
    for variant, t in times.items():
        rows.append(
            (
                f"Mitsuba {variant} {name} {intr.w}x{intr.h} {preset.spp} spp",
                f"{base:.3f} s",
                f"{t:.3f} s/image",
                f"{base / t:.2f}x",
            )
        )
    return rows


def cuboid_file(path: Path, radius: float) -> Path:
    """A one-frame particle file of the Cuboid (no solver needed for a first frame)."""
    from liphys.data.h5 import SceneRecord, write_scene_file

    x = cuboid(radius)
    n = len(x)
    z3 = np.zeros((0, 3), np.float32)
    rec = SceneRecord(
        "cuboid", x[None], np.zeros((1, n, 3), np.float32), np.zeros(1), np.zeros(n, np.int16),
        np.zeros(n, np.float32), np.zeros(n, np.float32), z3, z3,
        {"particle_radius": radius, "container": "box", "fps": 50.0},
    )  # fmt: skip
    write_scene_file(path, "test", rec)
    return path


def bench_initial(repeats: int) -> list[tuple]:
    from liphys.render.video import generate_video
    from liphys.stages.initial_state import estimate_initial

    preset = get_visual_preset("small", n_frames=1)
    with tempfile.TemporaryDirectory() as tmp:
        data = cuboid_file(Path(tmp) / "c.h5", 0.05)
        t0 = time.perf_counter()
        video = generate_video(data, Path(tmp) / "v", preset, workers=1, progress=False)
        t_video = time.perf_counter() - t0
        times = []
        for _ in range(max(1, repeats // 2)):
            t = time.perf_counter()
            estimate_initial(video, preset, progress=False)
            times.append(time.perf_counter() - t)
    return [
        (f"render 1 frame x {preset.n_views} views (small)", "", f"{t_video:.1f} s", ""),
        (f"initial state, small ({preset.grid_cells} cells, {preset.grid_iterations} it)", "",
         f"{statistics.median(times):.1f} s", ""),
    ]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rays", type=int, default=256, help="rays per PhysNeRF call")
    ap.add_argument("--skip-paper", action="store_true")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    rows = bench_physnerf("small", 0.05, args.rays, args.repeats)
    if not args.skip_paper:
        rows += bench_physnerf("paper", 0.025, args.rays // 2, args.repeats)
    rows += bench_images("small", 0.05, args.repeats)
    if not args.skip_paper:
        rows += bench_images("paper", 0.025, 1)
    rows += bench_initial(args.repeats)
    w = max(len(r[0]) for r in rows)
    print(f"\n| {'what':<{w}} | baseline | liphys | speed-up |")
    print(f"|{'-' * (w + 2)}|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]:<{w}} | {r[1]} | {r[2]} | {r[3]} |")


if __name__ == "__main__":
    main()
