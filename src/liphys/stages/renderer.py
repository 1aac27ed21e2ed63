"""Training PhysNeRF: pretraining on videos with known particles, and fine-tuning.

``liphys train renderer VIDEO... --out RUN`` fits the renderer to the images of several
visual scenes, each frame rendered from that frame's particles (a synthetic video's
true particles by default). ``--init RUN`` starts from a pretrained renderer, which is
how a new video's first frame is fitted from its estimated initial particles.

Each iteration draws one (video, frame) and a batch of its rays: half through pixels
that show the fluid, half anywhere the scene bounds are seen. The loss is NeRF's: the
squared error of the coarse and the fine colours, composited over the known
background. Adam, with the rate decaying exponentially to a tenth over the run. A run
folder holds ``config.json``, ``log.csv``, atomic checkpoints, ``metrics_start.json``
and ``metrics.json`` (PSNR of the held-out views before and after); ``--resume``
continues it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from liphys.cameras import camera_rays, ray_box
from liphys.data.files import write_json_atomic
from liphys.data.h5 import ParticleFile
from liphys.data.video import VideoFolder, View, over_background
from liphys.errors import ConfigError, DatasetError
from liphys.models.physnerf import PhysNeRF, PhysNeRFConfig
from liphys.presets import VisualPreset
from liphys.progress import tqdm
from liphys.store.checkpoint import (
    latest_checkpoint,
    load_checkpoint,
    read_run_config,
    refuse_other_run,
    reopen_log,
    save_step,
)
from liphys.store.loading import load_renderer, renderer_file


def read_particles(path) -> np.ndarray:
    """Positions ``[T, N, 3]`` of the first scene of a particle file."""
    with ParticleFile(path) as pf:
        if not pf.scenes:
            raise DatasetError(f"{path}: holds no scenes")
        return pf.group(pf.scenes[0])["positions"][()]


def model_config(preset: VisualPreset, radius: float, query: str = "fused") -> PhysNeRFConfig:
    return PhysNeRFConfig(
        particle_radius=radius,
        width=preset.nerf_width,
        depth=preset.nerf_depth,
        n_coarse=preset.n_coarse,
        n_fine=preset.n_fine,
        n_neighbours=preset.n_neighbours,
        radius_scale=preset.radius_scale,
        coarse_scale=preset.coarse_scale,
        query=query,
    )


class FrameRays:
    """Rays and target colours of one frame of a video, for sampling and evaluation."""

    def __init__(self, video: VideoFolder, t: int, device):
        self.views: list[View] = video.frames[t]
        rgba = torch.from_numpy(video.images(t))
        self.target = over_background(rgba, torch.from_numpy(video.background))  # [V, h, w, 3]
        self.alpha = rgba[..., 3]
        self.h, self.w = self.alpha.shape[1:]
        self.fg = torch.nonzero(self.alpha.reshape(-1) > 0.01).squeeze(1)
        self.bounds = video.bounds
        self.device = device

    def rays(self, flat: torch.Tensor):
        """Origins, directions, near, far, hit mask and target colours of flat pixel ids."""
        hw = self.h * self.w
        view, pix = flat // hw, flat % hw
        o = torch.empty(len(flat), 3)
        d = torch.empty(len(flat), 3)
        for v in torch.unique(view).tolist():
            sel = view == v
            uv = torch.stack([pix[sel] % self.w, pix[sel] // self.w], -1)
            vv = self.views[v]
            o[sel], d[sel] = camera_rays(torch.from_numpy(vv.c2w).float(), vv.intr, uv)
        near, far, hit = ray_box(o, d, *self.bounds)
        target = self.target.reshape(-1, 3)[flat]
        dev = self.device
        return o.to(dev), d.to(dev), near.to(dev), far.to(dev), hit.to(dev), target.to(dev)

    def sample(self, n: int, gen: torch.Generator, n_views: int | None = None) -> torch.Tensor:
        """``n`` flat pixel ids of the first ``n_views`` views: half on the fluid."""
        total = (n_views or len(self.views)) * self.h * self.w
        fg = self.fg[self.fg < total]
        n_fg = n // 2 if len(fg) else 0
        picks = [torch.randint(total, (n - n_fg,), generator=gen)]
        if n_fg:
            picks.append(fg[torch.randint(len(fg), (n_fg,), generator=gen)])
        return torch.cat(picks)


def render_rays(model: PhysNeRF, rays, particles, background, chunk: int = 4096, **kw):
    """Fine colour and opacity of rays (missing the bounds: background), in chunks."""
    o, d, near, far, hit, _ = rays
    rgb = background.expand(len(o), 3).clone()
    acc = torch.zeros(len(o), device=o.device)
    idx = torch.nonzero(hit).squeeze(1)
    for s in range(0, len(idx), chunk):
        i = idx[s : s + chunk]
        out = model(o[i], d[i], near[i], far[i], particles, background, **kw)
        rgb[i], acc[i] = out["rgb"], out["acc"]
    return rgb, acc


@torch.no_grad()
def render_view(model: PhysNeRF, frame: FrameRays, v: int, particles, background) -> np.ndarray:
    """The model's RGB image ``[h, w, 3]`` of view ``v`` of a frame."""
    hw = frame.h * frame.w
    flat = torch.arange(v * hw, (v + 1) * hw)
    rgb, _ = render_rays(model, frame.rays(flat), particles, background)
    return rgb.reshape(frame.h, frame.w, 3).cpu().numpy()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


@dataclass
class RendererRunConfig:
    videos: list[str]
    particles: list[str]
    preset: str
    preset_values: dict
    iterations: int
    frames: list[int] | None = None
    """Frames used (None: all)."""
    holdout_views: int = 0
    """The last this-many views of every frame are kept out of training for evaluation."""
    lr: float = 5e-4
    seed: int = 0
    device: str = "cpu"
    init: str | None = None
    model: dict = field(default_factory=dict)


CHECKPOINT_SECONDS = 300.0
"""A renderer run also checkpoints when this much wall time passed since the last."""


def _sources(cfg: RendererRunConfig):
    videos = [VideoFolder(v) for v in cfg.videos]
    parts = []
    for v, p in zip(videos, cfg.particles, strict=True):
        x = read_particles(p)
        used = [t for t in cfg.frames if t < v.n_frames] if cfg.frames else [v.n_frames - 1]
        need = max(used, default=-1) + 1
        if x.shape[0] < need:
            raise DatasetError(
                f"{p}: {x.shape[0]} frame(s) of particles, but {need} frames of video {v.path} "
                "are to be used; pass --frame to choose frames"
            )
        parts.append(x)
    return videos, parts


class RendererTrainer:
    """Pretraining or fine-tuning of PhysNeRF (see the module docstring)."""

    def __init__(self, run: Path, cfg: RendererRunConfig, rays_per_batch: int = 1024):
        self.run = Path(run)
        self.cfg = cfg
        self.rays_per_batch = rays_per_batch
        self.device = torch.device(cfg.device)
        self.videos, self.particles = _sources(cfg)
        radii = {v.radius for v in self.videos}
        if len(radii) != 1:
            raise ConfigError(f"videos of several particle radii {sorted(radii)}; use one")
        mc = PhysNeRFConfig.from_dict(cfg.model)
        if abs(mc.particle_radius - radii.pop()) > 1e-9:
            raise ConfigError(
                f"the renderer is for particle radius {mc.particle_radius}, the videos for "
                f"{self.videos[0].radius}"
            )
        torch.manual_seed(cfg.seed)
        self.model = PhysNeRF(mc).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda it: 0.1 ** (it / max(cfg.iterations, 1))
        )
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.step = 0
        self.pairs = [
            (i, t)
            for i, v in enumerate(self.videos)
            for t in (cfg.frames if cfg.frames is not None else range(v.n_frames))
            if t < v.n_frames
        ]
        if not self.pairs:
            raise ConfigError(f"no frames {cfg.frames} in the videos")
        self._cache: dict = {}

    def frame(self, i: int, t: int) -> FrameRays:
        if (i, t) not in self._cache:
            if len(self._cache) >= 8:
                self._cache.pop(next(iter(self._cache)))
            fr = FrameRays(self.videos[i], t, self.device)
            if len(fr.views) - self.cfg.holdout_views < 1:
                raise ConfigError(
                    f"--holdout-views {self.cfg.holdout_views} leaves no training view of "
                    f"{self.videos[i].path} ({len(fr.views)} views)"
                )
            self._cache[(i, t)] = fr
        return self._cache[(i, t)]

    def positions(self, i: int, t: int) -> torch.Tensor:
        return torch.from_numpy(self.particles[i][t]).float().to(self.device)

    def background(self, i: int) -> torch.Tensor:
        return torch.from_numpy(self.videos[i].background).to(self.device)

    def state(self) -> dict:
        return {
            "kind": "renderer",
            "model_kind": "physnerf",
            "step": self.step,
            "model": self.model.state_dict(),
            "model_config": self.model.config.to_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        }

    def load_state(self, ck: dict) -> None:
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.gen.set_state(ck["rng"])
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        self.step = int(ck["step"])

    def train_step(self) -> dict:
        i, t = self.pairs[int(torch.randint(len(self.pairs), (1,), generator=self.gen))]
        fr = self.frame(i, t)
        n_train_views = len(fr.views) - self.cfg.holdout_views  # the held-out views are last
        flat = fr.sample(self.rays_per_batch, self.gen, n_train_views)
        o, d, near, far, hit, target = fr.rays(flat)
        sel = torch.nonzero(hit).squeeze(1)
        if len(sel) == 0:
            raise ConfigError(
                f"no ray of frame {t} of {self.videos[i].path} crosses the scene bounds of "
                "scene.json; check the bounds and the cameras"
            )
        bg = self.background(i)
        out = self.model(
            o[sel], d[sel], near[sel], far[sel], self.positions(i, t), bg, perturb=True
        )
        loss_f = torch.mean((out["rgb"] - target[sel]) ** 2)
        loss_c = torch.mean((out["rgb_coarse"] - target[sel]) ** 2)
        loss = loss_f + loss_c
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.step += 1
        return {"loss": loss.item(), "psnr": -10 * math.log10(max(loss_f.item(), 1e-12))}

    def evaluate(self, max_frames: int = 3) -> dict:
        """PSNR of the held-out views (or all views without a hold-out) on some frames."""
        self.model.eval()
        scores = []
        pairs = self.pairs[:: max(1, len(self.pairs) // max_frames)][:max_frames]
        for i, t in pairs:
            fr = self.frame(i, t)
            first = len(fr.views) - self.cfg.holdout_views if self.cfg.holdout_views else 0
            for v in range(first, len(fr.views)):
                img = render_view(self.model, fr, v, self.positions(i, t), self.background(i))
                scores.append(psnr(img, fr.target[v].numpy()))
        self.model.train()
        return {
            "psnr": float(np.mean(scores)),
            "views": len(scores),
            "heldout": bool(self.cfg.holdout_views),
        }


LOG_FIELDS = ("step", "loss", "psnr", "lr", "seconds")


def train_renderer(
    run,
    cfg: RendererRunConfig | None = None,
    rays_per_batch: int = 1024,
    checkpoint_every: int = 500,
    progress: bool = True,
) -> dict:
    """Train (or, with ``cfg=None``, resume) a renderer run; returns its metrics."""
    run = Path(run)
    if cfg is None:
        saved = read_run_config(run)
        rays_per_batch = saved.pop("rays_per_batch", rays_per_batch)
        checkpoint_every = saved.pop("checkpoint_every", checkpoint_every)
        cfg = RendererRunConfig(**saved)
        resume = True
    elif (run / "config.json").exists():  # the same command again resumes; another refuses
        asked = {
            **asdict(cfg),
            "rays_per_batch": rays_per_batch,
            "checkpoint_every": checkpoint_every,
        }
        refuse_other_run(
            run, read_run_config(run), asked, "renderer run", f"pass --resume {run} to continue it"
        )
        resume = True
    else:
        resume = False
    trainer = RendererTrainer(run, cfg, rays_per_batch)
    ck = latest_checkpoint(run) if resume else None
    if ck is not None:
        trainer.load_state(load_checkpoint(ck, kind="renderer"))
    elif cfg.init:  # a new fine-tuning run, or one stopped before its first checkpoint
        ck_init = load_checkpoint(renderer_file(cfg.init), kind="renderer")
        trainer.model.load_state_dict(ck_init["model"])
    if not resume:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(
            run / "config.json",
            {**asdict(cfg), "rays_per_batch": rays_per_batch, "checkpoint_every": checkpoint_every},
        )
    start_path = run / "metrics_start.json"
    if not start_path.exists() and trainer.step == 0:  # the same views before training
        write_json_atomic(start_path, trainer.evaluate())
    fh, wr = reopen_log(run / "log.csv", LOG_FIELDS, trainer.step)
    with fh:
        bar = tqdm(
            total=cfg.iterations,
            initial=trainer.step,
            desc="renderer",
            unit="it",
            disable=not progress,
        )
        t0 = last_save = time.perf_counter()
        while trainer.step < cfg.iterations:
            m = trainer.train_step()
            if not math.isfinite(m["loss"]):
                raise ConfigError(
                    f"the renderer's loss became {m['loss']} at step {trainer.step}; lower --lr "
                    f"(the last good checkpoint is kept in {run / 'checkpoints'})"
                )
            wr.writerow(
                {
                    **m,
                    "step": trainer.step,
                    "lr": trainer.sched.get_last_lr()[0],
                    "seconds": round(time.perf_counter() - t0, 3),
                }
            )
            bar.update()
            bar.set_postfix(psnr=f"{m['psnr']:.1f}")
            due = time.perf_counter() - last_save >= CHECKPOINT_SECONDS
            if trainer.step % checkpoint_every == 0 or trainer.step == cfg.iterations or due:
                fh.flush()
                last_save = time.perf_counter()
                save_step(run, trainer.step, trainer.state(), keep=3)
        bar.close()
    metrics = trainer.evaluate()
    if start_path.exists():
        metrics["psnr_start"] = json.loads(start_path.read_text())["psnr"]
    write_json_atomic(run / "metrics.json", metrics)
    return metrics


def make_renderer_config(
    videos,
    preset: VisualPreset,
    preset_name: str,
    particles=None,
    iterations: int | None = None,
    frames: list[int] | None = None,
    holdout_views: int = 0,
    lr: float | None = None,
    seed: int = 0,
    device: str | None = None,
    init=None,
    query: str = "fused",
) -> RendererRunConfig:
    """A run config; a synthetic video's particles default to its true ones beside it."""
    from liphys.render.video import truth_path

    videos = [str(Path(v)) for v in videos]
    if not videos:
        raise ConfigError("give at least one video folder")
    if particles is None:
        particles = [truth_path(v) for v in videos]
        for v, p in zip(videos, particles, strict=True):
            if not p.is_file():
                raise DatasetError(
                    f"{v}: no particles given and no {p.name} beside it; pass --particles"
                )
    if len(particles) != len(videos):
        raise ConfigError(f"{len(videos)} videos but {len(particles)} particle files")
    radius = VideoFolder(videos[0]).radius
    if init:
        init_ck = load_checkpoint(renderer_file(init), kind="renderer")
        model = dict(init_ck["model_config"])
        model["query"] = query
    else:
        model = model_config(preset, radius, query).to_dict()
    iters = iterations or (preset.finetune_iterations if init else preset.renderer_iterations)
    if iters < 1:
        raise ConfigError(f"iterations must be >= 1, got {iters}")
    if holdout_views < 0:
        raise ConfigError(f"--holdout-views must be >= 0, got {holdout_views}")
    return RendererRunConfig(
        videos=videos,
        particles=[str(p) for p in particles],
        preset=preset_name,
        preset_values=asdict(preset),
        iterations=iters,
        frames=frames,
        holdout_views=holdout_views,
        lr=lr or (preset.finetune_lr if init else preset.renderer_lr),
        seed=seed,
        device=device or ("cuda" if torch.cuda.is_available() else "cpu"),
        init=str(init) if init else None,
        model=model,
    )


def evaluate_renderer(run, video, particles, frame: int = 0, views=None, device="cpu") -> dict:
    """PSNR of a renderer's images of ``views`` (default: all) of one frame of a video,
    rendered from ``particles`` (a particle file whose frame ``frame`` is used, or its
    only frame)."""
    video = video if isinstance(video, VideoFolder) else VideoFolder(video)
    if not 0 <= frame < video.n_frames:
        raise ConfigError(f"{video.path}: no frame {frame} (it has {video.n_frames})")
    x = read_particles(particles)
    x = x[frame] if len(x) > frame else x[-1]
    model = load_renderer(run, device)
    fr = FrameRays(video, frame, device)
    views = list(range(len(fr.views))) if views is None else list(views)
    bad = [v for v in views if not 0 <= v < len(fr.views)]
    if bad:
        n = len(fr.views)
        raise ConfigError(
            f"{video.path}: no view {', '.join(map(str, bad))}; frame {frame} has {n} views, "
            f"0 to {n - 1}: give --view with one of those"
        )
    pos = torch.from_numpy(x).float().to(device)
    bg = torch.from_numpy(video.background).to(device)
    scores = [psnr(render_view(model, fr, v, pos, bg), fr.target[v].numpy()) for v in views]
    return {
        "psnr": float(np.mean(scores)),
        "per_view": scores,
        "views": views,
        "particles": str(particles),
        "n_particles": int(len(x)),
    }
