"""Stage B: visual posterior inference (Section 4.2, Algorithm 1).

The simulator ``T_θ`` (a trained probabilistic Stage A model) and the renderer ``R_φ``
(PhysNeRF, warmed up on the video's first frame) are frozen. Each particle of the
estimated first frame gets a trainable Gaussian ``q(z_i) = N(μ_i, σ_i)`` over the latent
space; a rollout draws ``z_i`` from it at every step and moves the particles with the
transition alone, ``x_t = T_θ(x_{t-1}, z)``; the photometric error of the rendered frames
against the video's images, over rays of all observed frames, is minimised over ``μ, σ``
with Adam under a cosine schedule.

Gradients reach ``μ, σ`` through the rollout in one of two ways:

- ``"full"``: backpropagation through time, through every step's positions (CConv gives
  position gradients). With ``recompute`` each step's and each frame's activations
  (transition and renderer) are dropped after the forward pass and recomputed in the
  backward one (``torch.utils.checkpoint``), so memory grows with the rollout's states,
  not with the networks' activations.
- ``"detached"``: Algorithm 1's update, each step's input state detached, so the error of
  frame ``t`` reaches only the latent drawn at step ``t``.
- ``"batched"``: the same update as one batch (issue 25): the rollout runs without
  gradients, then every observed step is taken once more from its (detached) input
  state as one scene of a single batched transition call, which gives the same frames
  and the same gradients as ``"detached"`` with one forward and one backward pass.

A run folder holds ``log.csv``, ``checkpoints/`` and, when done, ``metrics.json``; the
same call again resumes from the newest checkpoint with the same result as an
uninterrupted run (the rays and latent draws come from saved generators).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from liphys.data.files import write_json_atomic
from liphys.data.video import VideoFolder
from liphys.errors import ConfigError, DatasetError
from liphys.models import SceneBatch, Simulator
from liphys.models.simulator import latent_std, raw_for_std
from liphys.stages.configs import (  # noqa: F401 - re-exported
    GRADIENTS,
    LOSSES,
    StageBConfig,
    parse_loss,
)
from liphys.store.checkpoint import latest_checkpoint, load_checkpoint, reopen_log, save_step

SEARCH_RAYS = 256
"""Fixed rays a frame on which a search (``latent_search``, the Sys-ID search) weighs the
photometric loss: each of its 21 rollouts renders them in every observed frame, and at
2048 (what ``evaluate`` reports on at ``small``) one search took over 10 minutes."""
KEEP_CHECKPOINTS = 2


class VisualPosterior(nn.Module):
    """``q(z_i) = N(μ_i, σ_i)`` for every particle of the first frame, ``[N, latent_dim]``."""

    def __init__(self, n: int, latent_dim: int, init_std: float = 1.0):
        super().__init__()
        self.mu = nn.Parameter(torch.zeros(n, latent_dim))
        self.raw_std = nn.Parameter(torch.full((n, latent_dim), raw_for_std(init_std)))

    @property
    def std(self) -> torch.Tensor:
        return latent_std(self.raw_std)

    def draw(self, generator: torch.Generator | None = None, sample: bool = True):
        if not sample:
            return self.mu
        eps = torch.randn(self.mu.shape, generator=generator, dtype=self.mu.dtype)
        return self.mu + self.std * eps


def body_index(bodies, n: int) -> torch.Tensor:
    """Each of ``n`` first-frame particles' fluid body (0, 1, ...; Section 5.3) as a long
    tensor ``[n]``, or a named error for one that does not give every particle its body."""
    body = torch.as_tensor(np.asarray(bodies), dtype=torch.long)
    if body.shape != (n,) or not n or int(body.min()) < 0:
        raise ConfigError(
            f"bodies has shape {tuple(body.shape)}, the first frame {n} particles; give "
            "each particle its body, 0, 1, ..."
        )
    return body


def check_latent_search(sim: Simulator, config: StageBConfig) -> None:
    """Refuse ``latent_search`` for a simulator whose latent reads no viscosity."""
    if config.latent_search and not getattr(sim, "reads_viscosity", False):
        raise ConfigError(
            "--b-latent-search sets the latent dimension that reads viscosity; this "
            "simulator's does not (train one with --transition sph_viscosity), so drop it"
        )


def check_simulator(sim: Simulator, video: VideoFolder | None, stage: str) -> None:
    """Refuse a simulator Stage B or C cannot use with this video (``None``: any video),
    saying why."""
    kind = sim.config.kind
    from liphys.models.config import VISCOSITY_READERS

    if stage == "sysid" and kind not in VISCOSITY_READERS:
        raise ConfigError(
            f"the Sys-ID baseline fits the viscosity and density a Sys-ID simulator takes, "
            f"got a {kind!r} model; use small-sysid or a run trained with --model sysid"
        )
    if stage == "pacnerf" and kind != "mpm":
        raise ConfigError(f"PAC-NeRF fits the viscosity of the MPM, got a {kind!r} model")
    if stage == "neurofluid" and kind in ("constant_velocity", "mpm"):
        raise ConfigError("the NeuroFluid baseline fine-tunes a learned transition")
    latent = getattr(sim, "probabilistic", False) and not getattr(sim, "global_latent", False)
    if stage in ("B", "C") and not latent:
        need = "a latent to infer" if stage == "B" else "a prior learner to adapt"
        raise ConfigError(
            f"Stage {stage} needs a probabilistic simulator with per-particle latents "
            f"({need}), got a {kind!r} model; train one with liphys train "
            "simulator --model probabilistic, or use the shipped small-probabilistic"
        )
    if video is None:
        return
    fps_dt = 1.0 / video.fps
    if abs(fps_dt - sim.config.dt) > 1e-6 * sim.config.dt:
        raise ConfigError(
            f"the video runs at {video.fps:g} frames/s, the simulator steps "
            f"{sim.config.dt:g} s; they must agree"
        )
    if not sim.config.fits_radius(video.radius):
        raise ConfigError(
            f"the video's particle radius is {video.radius:g} m, the simulator's "
            f"{sim.config.particle_radius:g} m; use a simulator trained at the video's "
            "radius (liphys models lists the shipped ones and their radii)"
        )


def video_batch(video: VideoFolder, n: int, sim: Simulator, device="cpu") -> SceneBatch:
    """The one-scene batch of a video's container (named in its ``scene.json``)."""
    name = video.scene.get("container")
    if not isinstance(name, str) or not name:
        raise ConfigError(
            f"{video.path / 'scene.json'} names no container; Stage B simulates the fluid in "
            "its container"
        )
    return container_batch(name, n, sim, device)


def container_batch(name: str, n: int, sim: Simulator, device="cpu") -> SceneBatch:
    """The one-scene batch of ``n`` fluid particles of unknown properties in container
    ``name``, its boundary particles at the simulator's particle radius."""
    from liphys.scenes import make_container

    bp, bn = make_container(name).boundary_particles(sim.config.particle_radius)
    item = {
        "box": torch.from_numpy(np.asarray(bp, np.float32)),
        "box_normals": torch.from_numpy(np.asarray(bn, np.float32)),
        "viscosity": torch.zeros(n),
        "density": torch.zeros(n),
    }
    return SceneBatch.from_samples([item], sim.config.radius, device)


def _recomputed(f, *args, recompute: bool):
    """``f(*args)``; with ``recompute`` (and autograd on) its activations are not kept
    but recomputed in the backward pass (``torch.utils.checkpoint``)."""
    if recompute and torch.is_grad_enabled():
        from torch.utils.checkpoint import checkpoint

        return checkpoint(f, *args, use_reentrant=False)
    return f(*args)


def _step(sim: Simulator, batch: SceneBatch, p, v, z, recompute: bool):
    def f(p, v, z):
        q, w, _ = sim.transition(p, v, z, batch, sim.gravity)
        return q, w

    return _recomputed(f, p, v, z, recompute=recompute)


def rollout_with_prior(sim, batch, x0, v0, steps: int, generator=None, sample: bool = True):
    """Positions ``x̂_1 .. x̂_steps`` of the simulator's own rollout from one frame, with
    autograd (a probabilistic model draws its latents from the prior learner, so the
    positions are differentiable in ψ), and the prior's ``(μ, σ)`` before each step
    (``None`` for a model without one)."""
    state = sim.begin(batch, x0[None], v0[None])
    state.generator = generator
    p, v = x0, v0
    pos, priors = [], []
    for _ in range(steps):
        priors.append(state.memory.get("next"))
        p, v = sim.advance(state, p, v, sample=sample)
        pos.append(p)
    return pos, priors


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
    recompute: bool = False,
) -> list[torch.Tensor]:
    """Positions ``x_1 .. x_steps [N, 3]`` of the transition driven by latents drawn
    from ``posterior`` at every step (see the module docstring for ``gradients``)."""
    if gradients == "batched":
        return _batched_rollout(sim, batch, x0, v0, posterior, steps, generator, sample)
    p, v = x0, v0
    out = []
    for _ in range(steps):
        if gradients == "detached":
            p, v = p.detach(), v.detach()
        z = posterior.draw(generator, sample)
        p, v = _step(sim, batch, p, v, z, recompute)
        out.append(p)
    return out


def tiled_batch(batch: SceneBatch, states: list[torch.Tensor], radius: float) -> SceneBatch:
    """A one-scene batch copied side by side once per state of ``states`` (``[N, 3]``
    positions each), each copy's walls cropped to what that state can reach."""
    if batch.n_scenes != 1:
        raise ConfigError(f"tiling needs a one-scene batch, got {batch.n_scenes} scenes")
    item = {"box": batch.box, "box_normals": batch.box_normals,
            "viscosity": batch.viscosity, "density": batch.density}  # fmt: skip
    crop = [p[None] for p in states]
    return SceneBatch.from_samples([item] * len(states), radius, batch.box.device, crop=crop)


def _batched_rollout(sim, batch, x0, v0, posterior, steps, generator, sample):
    """``gradients="batched"``: see the module docstring."""
    n = len(x0)
    eps = [
        torch.randn(posterior.mu.shape, generator=generator, dtype=posterior.mu.dtype)
        if sample else None
        for _ in range(steps)
    ]  # fmt: skip

    def z(e):
        return posterior.mu if e is None else posterior.mu + posterior.std * e

    p, v, inputs = x0, v0, []
    with torch.no_grad():
        for e in eps:
            inputs.append((p, v))
            p, v = _step(sim, batch, p, v, z(e), False)
    tiled = tiled_batch(batch, [a for a, _ in inputs], sim.config.radius)
    pos = torch.cat([a for a, _ in inputs])
    vel = torch.cat([b for _, b in inputs])
    q, _, _ = sim.transition(pos, vel, torch.cat([z(e) for e in eps]), tiled, sim.gravity)
    return list(torch.split(q, n))


def rollout_states(sim, batch, x0, v0, posterior, steps: int, generator) -> list[tuple]:
    """``(p, v)`` before each of ``steps`` steps of a rollout without gradients, latents
    drawn from ``posterior``: the states ``steps_from`` starts from."""
    out, p, v = [], x0, v0
    with torch.no_grad():
        for _ in range(steps):
            out.append((p, v))
            p, v = _step(sim, batch, p, v, posterior.draw(generator), False)
    return out


def steps_from(sim, batch, states, chosen: list[int], posterior, generator) -> list:
    """Frames ``chosen`` (1-based) each one step from its state before (``states[t-1]``),
    as one batched transition call with freshly drawn latents: a list over frames 1 ..
    max with the chosen ones filled (``StageBConfig.frames_per_step``)."""
    starts = [states[t - 1] for t in chosen]
    tiled = tiled_batch(batch, [a for a, _ in starts], sim.config.radius)
    z = torch.cat([posterior.draw(generator) for _ in chosen])
    pos, vel = torch.cat([a for a, _ in starts]), torch.cat([b for _, b in starts])
    q, _, _ = sim.transition(pos, vel, z, tiled, sim.gravity)
    out: list = [None] * max(chosen)
    for t, x in zip(chosen, torch.split(q, len(states[0][0])), strict=True):
        out[t - 1] = x
    return out


def frame_error(renderer, rays, positions, background, recompute: bool = False):
    """Mean squared colour error of one frame's rays ``(o, d, near, far, hit, target)``
    rendered from ``positions``; with ``recompute`` the renderer's activations are
    recomputed in the backward pass instead of kept."""
    o, d, near, far, hit, target = rays
    sel = torch.nonzero(hit).squeeze(1)

    def rgb(p):
        return renderer(o[sel], d[sel], near[sel], far[sel], p, background)["rgb"]

    out = _recomputed(rgb, positions, recompute=recompute)
    return torch.mean((out - target[sel]) ** 2)


class Photometric:
    """The photometric error of particle states against the video's frames."""

    def __init__(self, renderer, video: VideoFolder, frames: list[int], recompute=False):
        from liphys.stages.renderer import FrameRays

        self.renderer, self.frames, self.recompute = renderer, frames, recompute
        self.rays = {t: FrameRays(video, t, "cpu") for t in frames}
        self.background = torch.from_numpy(video.background)

    def sample(self, n: int, gen: torch.Generator) -> dict:
        return {t: self.rays[t].sample(n, gen) for t in self.frames}

    def __call__(self, positions: list[torch.Tensor], flats: dict, frames=None) -> torch.Tensor:
        """Mean squared colour error over the given rays of every frame (or of
        ``frames``); ``positions[t-1]`` is frame ``t``."""
        terms = [
            frame_error(self.renderer, self.rays[t].rays(flats[t]), positions[t - 1],
                        self.background, self.recompute)
            for t in (self.frames if frames is None else frames)
        ]  # fmt: skip
        return torch.stack(terms).mean()


SILHOUETTE_SIZE = 64
"""Width in pixels at which ``Silhouette`` compares masks (the height keeps the aspect)."""


def scaled_intrinsics(intr, width: int):
    """``intr`` of an image resampled to ``width`` pixels across (aspect kept)."""
    from liphys.cameras import Intrinsics

    sx = width / intr.w
    height = max(1, round(intr.h * sx))
    sy = height / intr.h
    return Intrinsics(intr.fl_x * sx, intr.fl_y * sy, intr.cx * sx, intr.cy * sy, width, height)


class Silhouette:
    """The video's masks (its alpha, or keyed on its plain background: ``VideoFolder.masks``)
    against Gaussian-splat silhouettes of the particle
    states (``models.splat``), every pixel of every view of every observed frame at
    ``size`` pixels across (issue 25): a loss that sees the whole image each iteration,
    where the photometric one sees a few rays. The mean squared difference, in [0, 1]."""

    name = "silhouette"

    def __init__(self, video: VideoFolder, frames: list[int], radius: float, size: int = 0):
        size = int(size or SILHOUETTE_SIZE)
        if size < 4:
            raise ConfigError(f"a silhouette needs at least 4 pixels across, got {size}")
        self.frames, self.radius = frames, float(radius)
        self.views, self.targets = {}, {}
        for t in frames:
            views = video.frames[t]
            alpha = torch.from_numpy(np.ascontiguousarray(video.masks(t)))
            cams = [(torch.from_numpy(np.asarray(v.c2w, np.float32)),
                     scaled_intrinsics(v.intr, size)) for v in views]  # fmt: skip
            self.views[t] = cams
            self.targets[t] = torch.stack([
                nn.functional.interpolate(a[None, None], size=(c[1].h, c[1].w), mode="area")[0, 0]
                for a, c in zip(alpha, cams, strict=True)
            ])  # fmt: skip

    def sample(self, n: int, gen: torch.Generator) -> dict:
        return {}

    def masks(self, positions: torch.Tensor, t: int) -> torch.Tensor:
        """``[V, h, w]``: the splat silhouettes of one state in frame ``t``'s views."""
        from liphys.models.splat import TRUNCATE, splat_silhouette

        return torch.stack([splat_silhouette(positions, c2w, intr, self.radius, truncate=TRUNCATE)
                            for c2w, intr in self.views[t]])  # fmt: skip

    def __call__(self, positions: list[torch.Tensor], flats: dict, frames=None) -> torch.Tensor:
        """``positions[t-1]`` is frame ``t``; ``frames``: only those (default: all)."""
        terms = [((self.masks(positions[t - 1], t) - self.targets[t]) ** 2).mean()
                 for t in (self.frames if frames is None else frames)]  # fmt: skip
        return torch.stack(terms).mean()


GEOMETRY_VOXEL = 0.75
"""Voxel edge of ``Geometry``'s hulls, in particle radii (37.5 mm at r = 0.05)."""


def nearest(a: torch.Tensor, b, tree=None) -> torch.Tensor:
    """Index into ``b`` of each point of ``a``'s nearest, found without a gradient by a
    k-d tree over ``b`` (``tree``: one built over it before, ``scipy.spatial.cKDTree``),
    so memory stays linear in the points."""
    from scipy.spatial import cKDTree

    if tree is None:
        tree = cKDTree(b.detach().cpu().numpy())
    _, idx = tree.query(a.detach().cpu().numpy())
    return torch.from_numpy(np.asarray(idx, np.int64)).to(a.device)


def chamfer(x: torch.Tensor, y: torch.Tensor, y_tree=None) -> torch.Tensor:
    """The symmetric Chamfer distance (m) between point sets ``x`` and ``y``: the mean
    distance from each point to the other set's nearest, both ways. The nearest pairs are
    found without a gradient (``y_tree``: a k-d tree over a fixed ``y``, built once), the
    distances of those pairs carry one (to either set)."""
    dx = x - y[nearest(x, y, y_tree)]
    dy = y - x[nearest(y, x)]
    return (dx.pow(2).sum(1) + 1e-12).sqrt().mean() + (dy.pow(2).sum(1) + 1e-12).sqrt().mean()


class Geometry:
    """Per-frame geometry (issue 25, GIC's 3D supervision): each observed frame's visual
    hull, carved from the masks of all its views (``VideoFolder.masks``: alpha, or keyed
    on a plain background) on a grid of ``GEOMETRY_VOXEL`` particle radii over the video's
    bounds, as the cloud of its voxels' centres; the loss is the symmetric Chamfer
    distance (m) between a state's particles and its frame's cloud, averaged over the
    frames. The hull holds the fluid and some space around it that no view rules out,
    the same for every candidate, so a rollout that fills the hull without leaving it
    scores best. It needs no renderer."""

    name = "geometry"

    def __init__(self, video: VideoFolder, frames: list[int], radius: float,
                 voxel: float = GEOMETRY_VOXEL):  # fmt: skip
        from scipy.spatial import cKDTree

        from liphys.stages.initial_state import centres, visual_hull, voxel_grid

        lo, hi = (np.asarray(b, np.float64) for b in video.bounds)
        h = float(voxel) * float(radius)
        cells = max(1, math.ceil(float((hi - lo).max()) / h - 1e-9))
        lo, h, shape = voxel_grid(lo, hi, cells)
        c = centres(lo, h, shape).astype(np.float32)
        self.frames, self.clouds, self.trees = frames, {}, {}
        for t in frames:
            hull = visual_hull(video, t, lo, h, shape)
            if not hull.any():
                raise DatasetError(
                    f"{video.path}: no voxel is seen as fluid by every camera at frame {t}, so "
                    "the geometry loss has nothing to compare there; learn with --loss "
                    "photometric"
                )
            cloud = c[hull.ravel()]
            self.clouds[t], self.trees[t] = torch.from_numpy(cloud), cKDTree(cloud)

    def sample(self, n: int, gen: torch.Generator) -> dict:
        return {}

    def __call__(self, positions: list[torch.Tensor], flats: dict, frames=None) -> torch.Tensor:
        """``positions[t-1]`` is frame ``t``; ``frames``: only those (default: all)."""
        terms = [chamfer(positions[t - 1], self.clouds[t], self.trees[t])
                 for t in (self.frames if frames is None else frames)]  # fmt: skip
        return torch.stack(terms).mean()


class Mixed:
    """A weighted sum of observation losses (``parse_loss``), each sampled on its own."""

    name = "loss"

    def __init__(self, parts: dict[str, tuple[float, object]]):
        self.parts = parts

    def sample(self, n: int, gen: torch.Generator) -> dict:
        return {k: obs.sample(n, gen) for k, (_, obs) in self.parts.items()}

    def __call__(self, positions: list[torch.Tensor], flats: dict, frames=None) -> torch.Tensor:
        return sum(w * obs(positions, flats[k], frames) for k, (w, obs) in self.parts.items())


class ParticleObservation:
    """One scene of a particle split file observed in place of a video (``liphys learn
    PARTICLES.h5``): its first frame (positions and recorded velocities) starts the
    rollout, its container's walls are the record's, and every later frame is observed
    particle by particle. Its viscosity and density are never read."""

    def __init__(
        self, path, scene: str | None = None, frames: int | None = None, at_most: int | None = None
    ):
        """``frames``: observe exactly that many (refused past the file's); without it,
        all of them, or ``at_most`` (a preset's) when the file has more."""
        from liphys.data.h5 import ParticleFile

        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigError(f"{self.path}: no such particle file")
        with ParticleFile(self.path) as pf:
            if not pf.scenes:
                raise ConfigError(f"{self.path}: holds no scenes")
            if scene is None:
                if len(pf.scenes) > 1:
                    shown = ", ".join(pf.scenes[:5]) + (" ..." if len(pf.scenes) > 5 else "")
                    raise ConfigError(
                        f"{self.path} holds {len(pf.scenes)} scenes ({shown}); say which one "
                        "with --scene-name"
                    )
                scene = pf.scenes[0]
            elif scene not in pf.scenes:
                shown = ", ".join(pf.scenes[:5]) + (" ..." if len(pf.scenes) > 5 else "")
                raise ConfigError(f"{self.path}: no scene {scene!r}; it has {shown}")
            rec = pf.read(scene)
        self.scene = scene
        if frames is None and at_most:
            frames = min(int(at_most), rec.n_frames)
        n = _frame_count(rec.n_frames, frames, f"{self.path} scene {scene}",
                         f"pass --frames {rec.n_frames} or less")  # fmt: skip
        self.n_frames = n
        self.positions = torch.from_numpy(np.asarray(rec.positions[:n], np.float32))
        self.velocities = torch.from_numpy(np.asarray(rec.velocities[:n], np.float32))
        self.radius = float(rec.attrs["particle_radius"])
        self.dt = float(rec.attrs["dt"])
        self.boundary = (
            torch.from_numpy(np.asarray(rec.boundary_positions, np.float32)),
            torch.from_numpy(np.asarray(rec.boundary_normals, np.float32)),
        )

    def check(self, sim: Simulator) -> None:
        """Refuse a simulator of another particle radius or step, saying which."""
        cfg = sim.config
        if not cfg.fits_radius(self.radius):
            raise ConfigError(
                f"{self.path} scene {self.scene} has particle radius {self.radius:g} m, the "
                f"simulator {cfg.particle_radius:g} m; use a simulator trained at that radius"
            )
        if abs(self.dt - cfg.dt) > 1e-6 * cfg.dt:
            raise ConfigError(
                f"{self.path} scene {self.scene} steps {self.dt:g} s between frames, the "
                f"simulator {cfg.dt:g} s; they must agree"
            )

    def sequence(self) -> dict:
        """The observed frames as a ``ParticleSequences`` item (what ``Simulator.rollout``
        reads), with zero viscosity and density: they are what is to be learned."""
        n = self.positions.shape[1]
        return {
            "pos": self.positions,
            "vel": self.velocities,
            "box": self.boundary[0],
            "box_normals": self.boundary[1],
            "viscosity": torch.zeros(n),
            "density": torch.zeros(n),
            "particle_radius": self.radius,
            "body_index": torch.zeros(n, dtype=torch.long),
            "scene": self.scene,
        }

    def batch(self, sim: Simulator, device="cpu") -> SceneBatch:
        return SceneBatch.from_samples([self.sequence()], sim.config.radius, device)


class ParticleError:
    """The one-to-one error (mean distance between particle i of the rollout and of the
    observation, m) over the observed frames: the loss of a fit to particles."""

    name = "particle"

    def __init__(self, positions: torch.Tensor, frames: list[int]):
        self.truth, self.frames = positions, frames

    def sample(self, n: int, gen: torch.Generator) -> dict:
        return {}

    def __call__(self, positions: list[torch.Tensor], flats: dict, frames=None) -> torch.Tensor:
        terms = [
            torch.sqrt(((positions[t - 1] - self.truth[t]) ** 2).sum(1) + 1e-12).mean()
            for t in (self.frames if frames is None else frames)
        ]
        return torch.stack(terms).mean()


def _frame_count(have: int, asked: int | None, where: str, hint: str) -> int:
    """The frames a fit observes (``asked``, default all ``have``), refused when there are
    fewer than 2 or more than ``where`` holds."""
    n = have if asked is None else int(asked)
    if n < 2:
        raise ConfigError(f"inference needs at least 2 frames of {where}, got {n}")
    if n > have:
        raise ConfigError(f"{where} has {have} frames, fewer than the {n} asked for; {hint}")
    return n


def observed_frames(video: VideoFolder, frames: int | None) -> list[int]:
    """Frames ``1 .. frames-1`` of the video (frame 0 is the initial state)."""
    hint = "pass fewer (--frames) or render a longer video"
    return list(range(1, _frame_count(video.n_frames, frames, str(video.path), hint)))


class VisualFit:
    """What Stages B and C share: frozen models, a photometric error over the observed
    frames, Adam under a cosine schedule, checkpoints, a log and resumption.

    A subclass names its ``KIND`` and ``LOG_FIELDS`` and the module it trains
    (``self.trained``), and implements ``rollout(sample=True)`` (the positions of frames
    1, 2, ...); ``train_step() -> dict`` (the logged values: an Adam step on
    ``step_loss()``) and ``evaluate() -> dict`` (fixed rays, no sampling) fit the
    photometric error of that rollout unless it overrides them."""

    KIND = ""
    LOG_FIELDS: tuple[str, ...] = ()
    DESC = ""

    def _setup(self, sim, renderer, video, x0, config, frames, run, stage: str, v0=None):
        """``video``: a video folder, or a ``ParticleObservation`` (then ``renderer`` is
        None, ``x0`` its first frame, and the loss is the particle error). ``v0``: the
        first frame's velocity ``[3]`` or ``[N, 3]`` (default: at rest, or the record's)."""
        particles = isinstance(video, ParticleObservation)
        if particles:
            self.video = None
            check_simulator(sim, None, stage)
            video.check(sim)
            n_frames = video.n_frames
        else:
            self.video = video if isinstance(video, VideoFolder) else VideoFolder(video)
            check_simulator(sim, self.video, stage)
            n_frames = self.video.n_frames
        self.frames = list(range(1, n_frames)) if frames is None else list(frames)
        if not self.frames or min(self.frames) < 1 or max(self.frames) >= n_frames:
            raise ConfigError(
                f"frames must lie in 1..{n_frames - 1} (frame 0 is the initial "
                f"state), got {self.frames}"
            )
        self.sim, self.config = sim.eval(), config
        self.renderer = None if renderer is None else renderer.eval()
        frozen = [*sim.parameters(), *(() if renderer is None else renderer.parameters())]
        for p in frozen:
            p.requires_grad_(False)
        self.gen = torch.Generator().manual_seed(config.seed)
        if particles:
            self.x0 = video.positions[0].clone()
            self._v0 = video.velocities[0].clone()
            self.batch = video.batch(sim)
            self.photometric = ParticleError(video.positions, self.frames)
        else:
            self.x0 = torch.as_tensor(np.asarray(x0), dtype=torch.float32)
            self._v0 = torch.zeros_like(self.x0)
            self.batch = video_batch(self.video, len(self.x0), sim)
            self.photometric = self._observation_loss(config)
        if v0 is not None:  # a velocity fitted before (Stage B's, for Stage C)
            self._v0 = torch.as_tensor(v0, dtype=torch.float32).expand_as(self.x0).clone()
        self.body_velocity = None
        if getattr(config, "fit_velocity", False):
            self.body_velocity = nn.Parameter(self._v0.mean(0).clone())
        self.loss_name = getattr(self.photometric, "name", "photometric")
        self.LOG_FIELDS = tuple(self.loss_name if f == "photometric" else f
                                for f in type(self).LOG_FIELDS)  # fmt: skip
        self.step = 0
        self.before: dict | None = None
        self.run = None if run is None else Path(run)

    def _observation_loss(self, config):
        """The video's loss of ``config.loss`` (``parse_loss``): one, or a ``Mixed`` sum."""
        weights = parse_loss(getattr(config, "loss", ""))
        recompute = bool(getattr(config, "recompute", False))
        parts = {}
        for name, w in weights.items():
            if name == "photometric":
                obs = Photometric(self.renderer, self.video, self.frames, recompute)
            elif name == "geometry":
                obs = Geometry(self.video, self.frames, self.video.radius)
            else:
                size = getattr(config, "silhouette_size", 0)
                obs = Silhouette(self.video, self.frames, self.video.radius, size)
            parts[name] = (w, obs)
        if len(parts) == 1 and next(iter(parts.values()))[0] == 1.0:
            return next(iter(parts.values()))[1]
        return Mixed(parts)

    @property
    def v0(self) -> torch.Tensor:
        """The first frame's velocity ``[N, 3]``: fixed, or the fitted body velocity."""
        if self.body_velocity is None:
            return self._v0
        return self.body_velocity.expand_as(self.x0)

    def _optimiser(self, params) -> None:
        params = list(params)
        if self.body_velocity is not None:
            params.append(self.body_velocity)
        self.opt = torch.optim.Adam(params, lr=self.config.lr)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, self.config.iterations)

    # -- state ------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "kind": self.KIND,
            "step": self.step,
            "config": asdict(self.config),
            "frames": self.frames,
            "trained": self.trained.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": self.gen.get_state(),
            "before": self.before,
            **({} if self.body_velocity is None else
               {"body_velocity": self.body_velocity.detach().clone()}),
        }  # fmt: skip

    def load_state(self, ck: dict) -> None:
        mine = self.trained.state_dict()
        for k, v in ck["trained"].items():
            if k not in mine or tuple(v.shape) != tuple(mine[k].shape):
                raise ConfigError(
                    f"the checkpoint's {k} does not fit this run (another first frame or "
                    "model); start a new run folder"
                )
        self.trained.load_state_dict(ck["trained"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.gen.set_state(ck["rng"])
        self.step = int(ck["step"])
        self.before = ck.get("before")
        if self.body_velocity is not None and "body_velocity" in ck:
            with torch.no_grad():
                self.body_velocity.copy_(ck["body_velocity"])

    def save(self) -> Path:
        return save_step(self.run, self.step, self.state(), KEEP_CHECKPOINTS)

    def extra_metrics(self) -> dict:
        return {}

    def start(self) -> None:
        """What a fresh run does after measuring ``before`` and before its first step."""

    def step_loss(self) -> torch.Tensor:
        """This iteration's observation loss: of a rollout (``self.rollout()``) on
        freshly sampled rays."""
        flats = self.photometric.sample(self.config.rays_per_frame, self.gen)
        return self.photometric(self.rollout(), flats)

    def train_step(self) -> dict:
        """One Adam step on ``step_loss``."""
        loss = self.step_loss()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return {self.loss_name: loss.item()}

    def fixed_rays(self, rays_per_frame: int | None = None, seed: int = 1) -> dict:
        """The rays ``evaluate`` reports on: ``rays_per_frame`` a frame (default: the
        config's ``eval_rays_per_frame``) from their own generator, the same every call."""
        n = self.config.eval_rays_per_frame if rays_per_frame is None else rays_per_frame
        return self.photometric.sample(n, torch.Generator().manual_seed(seed))

    @torch.no_grad()
    def evaluate(self, rays_per_frame: int | None = None, seed: int = 1) -> dict:
        """The photometric error of the rollout without sampling, on fixed rays."""
        flats = self.fixed_rays(rays_per_frame, seed)
        return {self.loss_name: float(self.photometric(self.rollout(sample=False), flats))}

    def fit(self, progress: bool = False) -> dict:
        """Run (or resume, when ``run`` holds checkpoints) to the configured iterations;
        the metrics: ``<name>_before`` and ``<name>_after`` of ``evaluate``."""
        import json

        from liphys.progress import tqdm

        cfg = self.config
        if self.run is not None:
            self.run.mkdir(parents=True, exist_ok=True)
            last = latest_checkpoint(self.run)
            if last is not None:
                self.load_state(load_checkpoint(last, kind=self.KIND))
            done = self.run / "metrics.json"
            if done.is_file() and self.step >= cfg.iterations:
                return json.loads(done.read_text())
            log_fh, log = reopen_log(self.run / "log.csv", self.LOG_FIELDS, self.step)
        if self.before is None:
            self.before = self.evaluate()
            self.start()
        rows = []
        bar = tqdm(total=cfg.iterations, initial=self.step, desc=self.DESC, disable=not progress)
        try:
            while self.step < cfg.iterations:
                t0 = time.perf_counter()
                lr = self.opt.param_groups[0]["lr"]
                row = self.train_step()
                self.sched.step()
                self.step += 1
                rows.append(row)
                bar.update(1)
                if self.run is not None:
                    vals = {k: f"{v:.6g}" for k, v in row.items()}
                    log.writerow({"step": self.step, "lr": f"{lr:.6g}", **vals,
                                  "seconds": f"{time.perf_counter() - t0:.4f}"})  # fmt: skip
                    log_fh.flush()
                    if self.step % cfg.checkpoint_every == 0 or self.step == cfg.iterations:
                        self.save()
        finally:
            bar.close()
            if self.run is not None:
                log_fh.close()
        after = self.evaluate()
        metrics = {f"{k}_before": v for k, v in self.before.items()}
        metrics.update({f"{k}_after": v for k, v in after.items()})
        metrics.update(iterations=self.step, **self.extra_metrics())
        if self.body_velocity is not None:
            metrics["body_velocity"] = self.body_velocity.detach().tolist()
        if self.run is None:
            return {**metrics, "rows": rows}
        write_json_atomic(self.run / "metrics.json", metrics)
        return metrics


class StageB(VisualFit):
    """Fit a visual posterior to a video through the frozen simulator and renderer."""

    KIND = "visual_posterior"
    LOG_FIELDS = ("step", "photometric", "lr", "seconds")
    DESC = "stage B"

    def __init__(self, sim, renderer, video, x0, config: StageBConfig, frames=None, run=None,
                 bodies=None):  # fmt: skip
        """``bodies``: each first-frame particle's fluid body ``[N]`` (0, 1, ...; Section
        5.3), for ``latent_search`` to read one viscosity a body (None: one body)."""
        check_latent_search(sim, config)
        self._setup(sim, renderer, video, x0, config, frames, run, "B")
        self.bodies = None if bodies is None else body_index(bodies, len(self.x0))
        self.posterior = VisualPosterior(len(self.x0), sim.config.latent_dim, config.init_std)
        self.trained = self.posterior
        self.searched: dict | None = None
        self._states: list | None = None  # frames_per_step: the rollout's cached states
        self._optimiser(self.posterior.parameters())

    def step_loss(self) -> torch.Tensor:
        """``frames_per_step``: the loss of a few drawn frames, each one batched step from
        the cached rollout's state before it (rerun every ``refresh_every`` iterations)."""
        if not self.config.frames_per_step:
            return super().step_loss()
        cfg, post = self.config, self.posterior
        if self._states is None or self.step % cfg.refresh_every == 0:
            self._states = rollout_states(
                self.sim, self.batch, self.x0, self.v0.detach(), post, max(self.frames), self.gen
            )
        k = min(cfg.frames_per_step, len(self.frames))
        pick = torch.randperm(len(self.frames), generator=self.gen)[:k].sort().values
        chosen = [self.frames[int(i)] for i in pick]
        flats = self.photometric.sample(cfg.rays_per_frame, self.gen)
        states = list(self._states)
        if self.body_velocity is not None:  # frame 1 steps from the fitted v0 itself
            states[0] = (self.x0, self.v0)
        positions = steps_from(self.sim, self.batch, states, chosen, post, self.gen)
        return self.photometric(positions, flats, chosen)

    def start(self) -> None:
        """``latent_init``, then ``latent_search``: the posterior means' dimension 0 set
        to the best reading, one for every particle; with ``bodies``, then each body's
        own, searched in turn with the others held at theirs (one round of coordinate
        search from the common reading)."""
        if self.config.latent_init == "prior":
            self.init_from_prior()
        if not self.config.latent_search:
            return
        self.searched = self._search(torch.ones(len(self.x0), dtype=torch.bool))
        k = 1 if self.bodies is None else int(self.bodies.max()) + 1
        if k > 1:
            self.searched["bodies"] = [self._search(self.bodies == j) for j in range(k)]

    def _search(self, which: torch.Tensor) -> dict:
        """The bracketing search of dimension 0's reading on the particles ``which``
        (the others as they are); sets it there and returns what it tried."""
        from liphys.models.simulator import to_unit
        from liphys.stages.identify import bracket_search

        rng = self.sim.config.viscosity_range
        top = self.sim.config.viscosity_max or rng[1]

        def loss_at(log_nu: float) -> float:
            with torch.no_grad():
                self.posterior.mu[which, 0] = float(to_unit(math.exp(log_nu), rng))
            return self.evaluate(rays_per_frame=SEARCH_RAYS)[self.loss_name]

        x, tried = bracket_search(loss_at, math.log(rng[0]), math.log(top))
        with torch.no_grad():
            self.posterior.mu[which, 0] = float(to_unit(math.exp(x), rng))
        return {"viscosity": math.exp(x), f"{self.loss_name}": tried[-1][1],
                "tried": [[math.exp(a), e] for a, e in tried]}  # fmt: skip

    def init_from_prior(self) -> None:
        """``latent_init="prior"``: the posterior's means set to each particle's mean of
        the prior's latent means over the model's own rollout from the first frame."""
        with torch.no_grad():
            _, priors = rollout_with_prior(
                self.sim, self.batch, self.x0, self.v0, max(self.frames), sample=False
            )
            means = [mu.reshape(self.posterior.mu.shape) for mu, _ in
                     (p for p in priors if p is not None)]  # fmt: skip
            self.posterior.mu.copy_(torch.stack(means).mean(0))

    def state(self) -> dict:
        return {**super().state(), "searched": self.searched}

    def load_state(self, ck: dict) -> None:
        super().load_state(ck)
        self.searched = ck.get("searched")

    def rollout(self, sample: bool = True) -> list[torch.Tensor]:
        return rollout_with_posterior(
            self.sim, self.batch, self.x0, self.v0, self.posterior, max(self.frames),
            self.config.gradients, self.gen, sample, self.config.recompute,
        )  # fmt: skip

    def extra_metrics(self) -> dict:
        return {
            "latent_mean": self.posterior.mu.detach().mean(0).tolist(),
            "latent_std": self.posterior.std.detach().mean(0).tolist(),
            **({} if self.searched is None else {"latent_search": self.searched}),
        }


def load_posterior(run) -> tuple[torch.Tensor, torch.Tensor]:
    """``μ, σ [N, latent_dim]`` of a finished (or the newest checkpoint of a) Stage B run."""
    last = latest_checkpoint(Path(run))
    if last is None:
        raise ConfigError(f"{run}: no Stage B checkpoint; run Stage B first")
    ck = load_checkpoint(last, kind="visual_posterior")
    post = VisualPosterior(*ck["trained"]["mu"].shape)
    post.load_state_dict(ck["trained"])
    return post.mu.detach().clone(), post.std.detach().clone()
