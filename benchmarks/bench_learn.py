"""Stages B and C: seconds and peak memory of one iteration, at the `small` and `paper`
sizes, and the memory of backpropagation through a whole rollout with and without
per-step recomputation.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_learn.py [--sizes small paper]
        [--steps 49 60] [--rays 32] [--repeats 2] [--modes "B full" ...]

One iteration is what ``StageB.train_step`` / ``StageC.train_step`` do: a rollout of
``--steps`` steps from the first frame (a Cuboid at the preset's particle radius in the
default box), PhysNeRF on ``--rays`` rays of every frame, the photometric error and its
backward pass (Stage C adds the KL to a fixed posterior). The models are untrained at
the preset's sizes (the cost does not depend on the weights); the rays pass through
the fluid's bounds from random directions, with random target colours. Each case runs in
its own process, after a one-step warm-up (kernels loaded); peak memory is the peak
resident set size during the measured iterations minus the resident size before them.
Modes: Stage B with full backpropagation through time, the same with per-step
recomputation of the transition and the renderer, Stage B detached (Algorithm 1), the
same as one batched step over all frames (``gradients="batched"``), ``B K frames,
refresh R`` (``--b-frames-per-step K --b-refresh-every R``: K drawn frames a step, each
one batched step from a rollout without gradients rerun every R iterations; the mean
over R iterations, the rerun included) and Stage C.
``--loss silhouette`` replaces PhysNeRF by the silhouette loss (Gaussian splats of the
particles in 5 views at 64 px against fixed random masks, every pixel of every frame);
``--loss geometry+silhouette`` (``learn``'s default) adds the geometry loss, the Chamfer
distance to a fixed cloud per frame (the first frame's box on a grid of 0.75 r, about the
size of the visual hull's cloud of a real video, k-d trees built before the clock).
``--issue24`` builds the model with issue 24's transition, as ``small-probabilistic-log``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import re
import time

import numpy as np
import torch

from bench_ops import _reset_peak, _status_mib

MODES = ("B full", "B full, recompute", "B detached", "B batched", "B 8 frames, refresh 5", "C")


def _models(size: str, recipe: dict | None = None):
    from liphys.models import SimulatorConfig, build_simulator
    from liphys.models.physnerf import PhysNeRF
    from liphys.presets import get_preset, get_simulator_preset, get_visual_preset
    from liphys.stages.renderer import model_config

    r = get_preset(size).particle_radius
    sp = get_simulator_preset(size)
    torch.manual_seed(0)
    sim = build_simulator(
        SimulatorConfig(
            kind="probabilistic",
            **(recipe or {}),
            particle_radius=r,
            channels=sp.channels,
            encoder_channels=sp.encoder_channels,
            gru_hidden=sp.gru_hidden,
        )
    ).eval()
    vp = get_visual_preset(size)
    rend = PhysNeRF(model_config(vp, r)).eval()
    for p in [*sim.parameters(), *rend.parameters()]:
        p.requires_grad_(False)
    return sim, rend, r


def _scene(sim, r: float, steps: int, rays: int):
    from liphys.cameras import ray_box
    from liphys.scenes.bodies import Cuboid
    from liphys.stages.stage_b import container_batch

    x0 = Cuboid().sample(r) + np.array([0.0, 1.0, 0.0])
    x0 = torch.from_numpy(x0.astype(np.float32))
    batch = container_batch("box", len(x0), sim)
    g = torch.Generator().manual_seed(1)
    lo, hi = torch.tensor([-1.0, 0.0, -1.0]), torch.tensor([1.0, 2.0, 1.0])
    frames = []
    for _ in range(steps):
        d = torch.nn.functional.normalize(torch.randn(rays, 3, generator=g), dim=1)
        aim = lo + (hi - lo) * torch.rand(rays, 3, generator=g)
        o = aim - 4.0 * d
        near, far, hit = ray_box(o, d, lo, hi)
        frames.append((o, d, near, far, hit, torch.rand(rays, 3, generator=g)))
    return x0, batch, frames


def _photometric(rend, frames, positions, bg, recompute=False, chosen=None):
    from liphys.stages.stage_b import frame_error

    ts = range(1, len(frames) + 1) if chosen is None else chosen
    terms = [frame_error(rend, frames[t - 1], positions[t - 1], bg, recompute) for t in ts]
    return torch.stack(terms).mean()


def _silhouette_loss(r: float, steps: int):
    """A loss over ``steps`` frames of splat silhouettes against fixed random masks."""
    from liphys.models.splat import TRUNCATE, silhouettes
    from liphys.presets import get_visual_preset
    from liphys.render.video import rig_for

    rig = get_visual_preset("small", n_views=5, width=64, height=64)
    cams, intr = rig_for((np.array([-1.2, 0.0, -0.8]), np.array([1.2, 2.0, 0.8])), rig, seed=0)
    g = torch.Generator().manual_seed(2)
    targets = [torch.rand(len(cams), 64, 64, generator=g) for _ in range(steps)]

    def loss(positions, chosen=None):
        ts = range(1, len(positions) + 1) if chosen is None else chosen
        terms = [((silhouettes(positions[t - 1], cams, intr, r, truncate=TRUNCATE)
                   - targets[t - 1]) ** 2).mean() for t in ts]  # fmt: skip
        return torch.stack(terms).mean()

    return loss


def _geometry_loss(x0: torch.Tensor, r: float, steps: int):
    """The Chamfer distance to a fixed cloud per frame: the first frame's bounding box,
    padded by 2 r, on a grid of ``GEOMETRY_VOXEL`` r, moved down 1 cm a frame."""
    from scipy.spatial import cKDTree

    from liphys.stages.stage_b import GEOMETRY_VOXEL, chamfer

    lo, hi = x0.min(0).values - 2 * r, x0.max(0).values + 2 * r
    h = GEOMETRY_VOXEL * r
    axes = [torch.arange(float(a), float(b), h) for a, b in zip(lo, hi, strict=True)]
    box = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    clouds = [box - torch.tensor([0.0, 0.01 * t, 0.0]) for t in range(1, steps + 1)]
    trees = [cKDTree(c.numpy()) for c in clouds]

    def loss(positions, chosen=None):
        ts = range(1, len(positions) + 1) if chosen is None else chosen
        terms = [chamfer(positions[t - 1], clouds[t - 1], trees[t - 1]) for t in ts]
        return torch.stack(terms).mean()

    return loss


def _case(size, mode, steps, rays, repeats, loss_kind, recipe, out) -> None:
    from liphys.models.simulator import kl_diag_gaussians
    from liphys.stages.stage_b import VisualPosterior, rollout_with_posterior
    from liphys.stages.stage_c import PriorLearner, rollout_with_prior

    torch.set_num_threads(1)
    sim, rend, r = _models(size, recipe)
    x0, batch, frames = _scene(sim, r, steps, rays)
    v0 = torch.zeros_like(x0)
    bg = torch.ones(3)
    gen = torch.Generator().manual_seed(0)
    sil = _silhouette_loss(r, steps) if "silhouette" in loss_kind else None
    geo = _geometry_loss(x0, r, steps) if "geometry" in loss_kind else None

    def observe(pos, recompute=False, chosen=None):
        if sil is not None:
            extra = 0.0 if geo is None else geo(pos[: len(frames)], chosen)
            return sil(pos[: len(frames)], chosen) + extra
        return _photometric(rend, frames, pos, bg, recompute, chosen)

    few = _few_frames(mode)

    if mode == "C":
        psi = PriorLearner(sim)
        for p in psi.parameters():
            p.requires_grad_(True)
        mu_hat = torch.zeros(len(x0), sim.config.latent_dim)
        std_hat = torch.ones_like(mu_hat)

        def iteration():
            pos, priors = rollout_with_prior(sim, batch, x0, v0, len(frames), gen)
            kl = torch.stack([kl_diag_gaussians(mu_hat, std_hat, m, s).mean() for m, s in priors])
            loss = observe(pos) + 0.01 * kl.mean()
            psi.zero_grad()
            loss.backward()
    elif few:
        from liphys.stages.stage_b import rollout_states, steps_from

        post = VisualPosterior(len(x0), sim.config.latent_dim)
        k, every = few
        held = {"i": 0, "states": None}

        def iteration():
            if held["i"] % every == 0:
                held["states"] = rollout_states(sim, batch, x0, v0, post, len(frames), gen)
            held["i"] += 1
            n = len(held["states"])
            chosen = sorted((torch.randperm(n, generator=gen)[:k] + 1).tolist())
            pos = steps_from(sim, batch, held["states"], chosen, post, gen)
            post.zero_grad()
            observe(pos, chosen=chosen).backward()
    else:
        post = VisualPosterior(len(x0), sim.config.latent_dim)
        grads = next((g for g in ("detached", "batched") if g in mode), "full")

        def iteration():
            pos = rollout_with_posterior(
                sim, batch, x0, v0, post, len(frames), grads, gen, recompute="recompute" in mode
            )
            post.zero_grad()
            observe(pos, "recompute" in mode).backward()

    # Warm-up on a one-step rollout (kernels loaded), so that the measured iteration's
    # memory is its own and not held over from a full iteration before it.
    full = frames
    frames = full[:1]
    iteration()
    frames = full
    base = _reset_peak()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(few[1] if few else 1):  # a few-frame mode: one whole refresh cycle
            iteration()
        times.append((time.perf_counter() - t0) / (few[1] if few else 1))
    out.put(
        {
            "size": size,
            "mode": mode,
            "loss": loss_kind,
            "particles": len(x0),
            "s_per_iteration": min(times),
            "peak_mib": _status_mib("VmHWM") - base,
        }
    )


def _few_frames(mode: str) -> tuple[int, int] | None:
    """``(K, R)`` of a mode ``B K frames, refresh R``; None for the others."""
    m = re.fullmatch(r"B (\d+) frames, refresh (\d+)", mode)
    return (int(m.group(1)), int(m.group(2))) if m else None


def run_case(*args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_case, args=(*args, q))
    proc.start()
    res = q.get()
    proc.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["small", "paper"])
    ap.add_argument(
        "--steps", type=int, nargs="+", default=[49, 60], help="rollout steps (default 49 60)"
    )
    ap.add_argument("--rays", type=int, default=32, help="rays per frame")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=list(MODES))
    ap.add_argument("--loss", choices=("photometric", "silhouette", "geometry+silhouette"),
                    default="photometric")  # fmt: skip
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument(
        "--issue24", action="store_true",
        help="the model with issue 24's transition (SPH viscosity, conserved momentum, "
        "relative velocities), as the shipped small-probabilistic-log runs",
    )  # fmt: skip
    args = ap.parse_args()
    from bench_simulator import ISSUE24_RECIPE

    recipe = ISSUE24_RECIPE if args.issue24 else None
    rows = []
    what = f"{args.rays} rays per frame" if args.loss == "photometric" else args.loss
    print(f"{what}, one thread, best of {args.repeats}")
    print("| size | particles | steps | mode | s / iteration | peak MiB |")
    print("|---|---:|---:|---|---:|---:|")
    for size in args.sizes:
        for steps in args.steps:
            for mode in args.modes:
                r = run_case(size, mode, steps, args.rays, args.repeats, args.loss, recipe)
                rows.append({**r, "steps": steps})
                print(
                    f"| {size} | {r['particles']} | {steps} | {mode} "
                    f"| {r['s_per_iteration']:.2f} | {r['peak_mib']:.0f} |",
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
