"""Stage B: visual posterior inference (Section 4.2, Algorithm 1), first slice.

Experimental: the pieces run end to end, but on a synthetic check (a video drawn by the
frozen renderer from a rollout with every latent at z* = 1.5) the photometric error on
the posterior means is lowest at z* while Adam on the per-particle ``μ`` does not get
there: at ``μ = 0`` the per-particle gradients point either way (half of them each
sign). No command uses this module yet (issue 11).

The simulator ``T_θ`` (a trained probabilistic Stage A model) and the renderer ``R_φ``
(PhysNeRF) are frozen. Each particle of the estimated first frame gets a trainable
Gaussian ``q(z_i) = N(μ_i, σ_i)`` over the latent space; a rollout draws ``z_i`` from it
at every step and moves the particles with the transition alone, ``x_t = T_θ(x_{t-1},
z)``; the photometric error of the rendered frames against the video's images, over
rays of all training frames, is minimised over ``μ, σ`` with Adam.

Gradients reach ``μ, σ`` through the rollout in one of two ways:

- ``"full"``: backpropagation through time, through every step's positions (CConv gives
  position gradients);
- ``"detached"``: Algorithm 1's update, each step's input state detached, so the error of
  frame ``t`` reaches only the latent drawn at step ``t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from liphys.data.video import VideoFolder
from liphys.errors import ConfigError
from liphys.models import SceneBatch, Simulator

GRADIENTS = ("full", "detached")


@dataclass(frozen=True)
class StageBConfig:
    """Sizes of visual posterior inference (Appendix D.2: Adam at 1e-4, cosine)."""

    iterations: int = 200
    lr: float = 1e-4
    rays_per_frame: int = 512
    gradients: str = "full"
    init_std: float = 1.0
    seed: int = 0

    def __post_init__(self):
        if self.gradients not in GRADIENTS:
            raise ConfigError(f"gradients must be one of {GRADIENTS}, got {self.gradients!r}")
        if self.iterations < 1 or self.rays_per_frame < 1 or not self.lr > 0:
            raise ConfigError("Stage B needs iterations, rays per frame and lr above zero")


class VisualPosterior(nn.Module):
    """``q(z_i) = N(μ_i, σ_i)`` for every particle of the first frame, ``[N, latent_dim]``."""

    def __init__(self, n: int, latent_dim: int, init_std: float = 1.0):
        super().__init__()
        self.mu = nn.Parameter(torch.zeros(n, latent_dim))
        raw = math.log(math.expm1(max(init_std - 1e-3, 1e-6)))  # softplus^-1
        self.raw_std = nn.Parameter(torch.full((n, latent_dim), raw))

    @property
    def std(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw_std) + 1e-3

    def draw(self, generator: torch.Generator | None = None, sample: bool = True):
        if not sample:
            return self.mu
        eps = torch.randn(self.mu.shape, generator=generator, dtype=self.mu.dtype)
        return self.mu + self.std * eps


def video_batch(video: VideoFolder, n: int, sim: Simulator, device="cpu") -> SceneBatch:
    """The one-scene batch of a video's container (named in its ``scene.json``), with the
    container's boundary particles at the simulator's particle radius."""
    from liphys.scenes import make_container

    name = video.scene.get("container")
    if not isinstance(name, str):
        raise ConfigError(
            f"{video.path / 'scene.json'} names no container; Stage B simulates the fluid in "
            "its container"
        )
    bp, bn = make_container(name).boundary_particles(sim.config.particle_radius)
    item = {
        "box": torch.from_numpy(np.asarray(bp, np.float32)),
        "box_normals": torch.from_numpy(np.asarray(bn, np.float32)),
        "viscosity": torch.zeros(n),
        "density": torch.zeros(n),
    }
    return SceneBatch.from_samples([item], sim.config.radius, device)


def rollout_with_posterior(
    sim: Simulator,
    batch: SceneBatch,
    x0: torch.Tensor,
    v0: torch.Tensor,
    posterior: VisualPosterior,
    steps: int,
    gradients: str = "full",
    generator: torch.Generator | None = None,
    sample: bool = True,
) -> list[torch.Tensor]:
    """Positions ``x_1 .. x_steps [N, 3]`` of the transition driven by latents drawn
    from ``posterior`` at every step (see the module docstring for ``gradients``)."""
    p, v = x0, v0
    out = []
    for _ in range(steps):
        if gradients == "detached":
            p, v = p.detach(), v.detach()
        z = posterior.draw(generator, sample)
        p, v, _ = sim.transition(p, v, z, batch, sim.gravity)
        out.append(p)
    return out


class StageB:
    """Fit a visual posterior to a video through the frozen simulator and renderer."""

    def __init__(self, sim, renderer, video, x0, config: StageBConfig, frames=None):
        from liphys.stages.renderer import FrameRays

        if not getattr(sim, "probabilistic", False) or getattr(sim, "global_latent", False):
            raise ConfigError(
                f"Stage B needs a probabilistic simulator with per-particle latents, got a "
                f"{sim.config.kind!r} model"
            )
        self.video = video if isinstance(video, VideoFolder) else VideoFolder(video)
        fps_dt = 1.0 / self.video.fps
        if abs(fps_dt - sim.config.dt) > 1e-6 * sim.config.dt:
            raise ConfigError(
                f"the video runs at {self.video.fps:g} frames/s, the simulator steps "
                f"{sim.config.dt:g} s; they must agree"
            )
        if not sim.config.fits_radius(self.video.radius):
            raise ConfigError(
                f"the video's particle radius is {self.video.radius:g} m, the simulator's "
                f"{sim.config.particle_radius:g} m"
            )
        self.frames = list(range(1, self.video.n_frames)) if frames is None else list(frames)
        if not self.frames or min(self.frames) < 1 or max(self.frames) >= self.video.n_frames:
            raise ConfigError(
                f"frames must lie in 1..{self.video.n_frames - 1} (frame 0 is the initial "
                f"state), got {self.frames}"
            )
        self.sim, self.renderer, self.config = sim.eval(), renderer.eval(), config
        for p in [*sim.parameters(), *renderer.parameters()]:
            p.requires_grad_(False)
        self.x0 = torch.as_tensor(np.asarray(x0), dtype=torch.float32)
        self.v0 = torch.zeros_like(self.x0)
        self.batch = video_batch(self.video, len(self.x0), sim)
        self.posterior = VisualPosterior(len(self.x0), sim.config.latent_dim, config.init_std)
        self.opt = torch.optim.Adam(self.posterior.parameters(), lr=config.lr)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, config.iterations)
        self.gen = torch.Generator().manual_seed(config.seed)
        self.rays = {t: FrameRays(self.video, t, "cpu") for t in self.frames}
        self.background = torch.from_numpy(self.video.background)
        self.step = 0

    def photometric(self, positions: list[torch.Tensor], flats: dict) -> torch.Tensor:
        """Mean squared colour error over the given rays of every training frame."""
        terms = []
        for t in self.frames:
            o, d, near, far, hit, target = self.rays[t].rays(flats[t])
            sel = torch.nonzero(hit).squeeze(1)
            out = self.renderer(
                o[sel], d[sel], near[sel], far[sel], positions[t - 1], self.background
            )
            terms.append(torch.mean((out["rgb"] - target[sel]) ** 2))
        return torch.stack(terms).mean()

    def train_step(self) -> float:
        flats = {t: self.rays[t].sample(self.config.rays_per_frame, self.gen) for t in self.frames}
        pos = rollout_with_posterior(
            self.sim,
            self.batch,
            self.x0,
            self.v0,
            self.posterior,
            max(self.frames),
            self.config.gradients,
            self.gen,
        )
        loss = self.photometric(pos, flats)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.step += 1
        return loss.item()

    @torch.no_grad()
    def evaluate(self, rays_per_frame: int = 2048, seed: int = 1) -> float:
        """The photometric error of the rollout on the posterior means, on fixed rays."""
        gen = torch.Generator().manual_seed(seed)
        flats = {t: self.rays[t].sample(rays_per_frame, gen) for t in self.frames}
        pos = rollout_with_posterior(
            self.sim, self.batch, self.x0, self.v0, self.posterior, max(self.frames),
            sample=False,
        )  # fmt: skip
        return float(self.photometric(pos, flats))

    def fit(self, progress: bool = False) -> dict:
        from liphys.progress import tqdm

        before = self.evaluate()
        losses = []
        for _ in tqdm(range(self.config.iterations), desc="stage B", disable=not progress):
            losses.append(self.train_step())
        return {"photometric_before": before, "photometric_after": self.evaluate(),
                "losses": losses}  # fmt: skip
