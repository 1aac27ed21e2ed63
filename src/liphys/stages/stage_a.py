"""Stage A: train a particle simulator on the particle dataset (Section 4.1, Eq. 2).

``train_simulator(run, data, kind, preset)`` starts a run folder; ``resume(run)`` goes
on from its newest checkpoint with nothing but that folder. Every iteration draws
``batch_size`` windows (``window_in`` given frames, ``window_out`` predicted ones) with a
generator whose state is checkpointed, so a resumed run is the run that was never
stopped, bit for bit.

Adam at ``lr``, halved every ``decay_every`` of the run from ``decay_start`` (the paper:
1e-3, every 5k iterations from 25k of 50k). A loss or gradient that is not finite
stops the run with a message; the last checkpoint stays the last good one.

Several processes (``torchrun --nproc-per-node N liphys train simulator ...``) train
one model with DistributedDataParallel: each takes its share of every batch and rank 0
writes the run folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

import liphys
from liphys.data import ParticleWindows
from liphys.data.files import split_path, write_bytes_atomic, write_json_atomic
from liphys.errors import ConfigError, DatasetError, LiphysError
from liphys.models import Simulator, SimulatorConfig, build_simulator
from liphys.models.cconv_net import remap_fluid_inputs, to_antisymmetric
from liphys.models.config import GRAPH_NETWORKS, LOSS_FIELDS
from liphys.models.simulator import input_columns, raw_for_std
from liphys.presets import SimulatorPreset, get_simulator_preset
from liphys.progress import tqdm
from liphys.stages.configs import PUSHFORWARD_DRAWS, SCENE_DRAWS
from liphys.store.checkpoint import (
    field_defaults,
    latest_checkpoint,
    load_checkpoint,
    read_run_config,
    refuse_other_run,
    run_differences,
    save_step,
)
from liphys.store.loading import load_simulator
from liphys.store.registry import DLF_CHANNELS, dlf_state_dict, dlf_weights_path

LOG_FIELDS = ("step", "total", "position", "kl", "lr", "windows", "particles", "seconds")
KEEP_CHECKPOINTS = 3
CHECKPOINT_SECONDS = 300.0
"""A single-process run also checkpoints when this much wall time passed since the last."""


class TrainingError(LiphysError):
    """Training cannot go on (a non-finite loss); the run folder says where it stopped."""


@dataclass(frozen=True)
class TrainConfig:
    """One Stage A run, as saved in its ``config.json``."""

    data: tuple[str, ...]
    """Training split files."""
    preset: str
    sizes: SimulatorPreset
    model: SimulatorConfig
    window_in: int = 2
    """Given frames per window (the paper: 2; 5 for the visual stages)."""
    window_out: int = 2
    """Predicted frames per window (the paper: 2; 5 for the visual stages)."""
    seed: int = 0
    device: str = "cpu"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        sizes = dict(d["sizes"])
        for k in ("channels", "encoder_channels", "window", "compare_schedule"):
            if k in sizes:
                sizes[k] = tuple(sizes[k])
        d["sizes"] = SimulatorPreset(**sizes)
        d["model"] = SimulatorConfig.from_dict(d["model"])
        d["data"] = tuple(d["data"])
        return cls(**d)


def _split_paths(data) -> tuple[str, ...]:
    """The training split files of a dataset folder (``train.h5``) or files given."""
    items = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    return tuple(str(split_path(item, "train").resolve()) for item in items)


def _dataset_radius(ds: ParticleWindows) -> float:
    """The datasets' particle radius, refusing datasets of different radii or frame times
    (``--data A B``)."""
    seen = {}
    for fi, scene, _ in ds.files.index:
        if fi not in seen:
            a = ds.files.file(fi).group(scene).attrs
            seen[fi] = (float(a["particle_radius"]), float(a["dt"]))
    (r, dt), paths = seen[0], ds.files.paths
    for fi, (r2, dt2) in seen.items():
        if abs(r2 - r) > 1e-9 * r or abs(dt2 - dt) > 1e-9 * dt:
            raise DatasetError(
                f"{paths[fi]}: particle radius {r2:g} m and frame time {dt2:g} s, but "
                f"{paths[0]} has {r:g} m and {dt:g} s; train on datasets made alike"
            )
    return r


def _dist():
    """(rank, world size), initialising torch.distributed under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def make_config(
    data,
    kind: str = "probabilistic",
    preset: str = "small",
    window: tuple[int, int] | None = None,
    seed: int = 0,
    device: str | None = None,
    **overrides,
) -> TrainConfig:
    """A run's config from a dataset and a preset; ``overrides`` change preset fields,
    and those named in ``LOSS_FIELDS`` (``beta``, the weight of the KL term, and the
    other loss settings) the model's, where not None; ``window`` (given, predicted)
    defaults to the preset's."""
    model_fields = {k: v for k in LOSS_FIELDS if (v := overrides.pop(k, None)) is not None}
    burn_in = model_fields.get("burn_in")
    sizes = get_simulator_preset(preset, **overrides)
    window = tuple(sizes.window if window is None else window)
    if window[0] < 1 or window[1] < 1:
        raise ConfigError(f"--window needs at least 1 given and 1 predicted frame, got {window}")
    if burn_in is not None and not 0 <= burn_in < window[0]:
        raise ConfigError(
            f"--burn-in {burn_in}: the chains need at least one trained given frame after the "
            f"burn-in; give --window {burn_in + 2} {window[1]} or more given frames"
        )
    if burn_in and kind not in ("probabilistic", "global_latent"):
        raise ConfigError(f"--burn-in: a {kind} model has no latent chains to burn in")
    if sizes.pushforward < 0:
        raise ConfigError(f"--pushforward {sizes.pushforward}: give 0 or more frames")
    if not 0.0 <= sizes.free_flight <= 1.0:
        raise ConfigError(
            f"--free-flight {sizes.free_flight:g}: give the share of windows, from 0 to 1"
        )
    bad = [m for m in sizes.compare_schedule if not 1 <= m <= window[1]]
    if bad:
        raise ConfigError(
            f"--compare-schedule {' '.join(map(str, sizes.compare_schedule))}: each part "
            f"compares 1 to {window[1]} frames (the window's predicted ones); give --window "
            f"{window[0]} {max(sizes.compare_schedule)} or smaller numbers"
        )
    if sizes.scene_draw not in SCENE_DRAWS:
        raise ConfigError(
            f"--scene-draw {sizes.scene_draw!r}: choose one of " + ", ".join(SCENE_DRAWS)
        )
    if sizes.pushforward_draw not in PUSHFORWARD_DRAWS:
        raise ConfigError(
            f"--pushforward-draw {sizes.pushforward_draw!r}: choose one of "
            + ", ".join(PUSHFORWARD_DRAWS)
        )
    paths = _split_paths(data)
    sizes = replace(sizes, window=window)
    ds = ParticleWindows(paths, k=window[0], m=window[1])
    g = ds.files.file(ds.files.index[0][0]).group(ds.files.index[0][1])
    model = SimulatorConfig(
        kind=kind,
        particle_radius=_dataset_radius(ds),
        dt=float(g.attrs["dt"]),
        channels=sizes.channels,
        encoder_channels=sizes.encoder_channels,
        gru_hidden=sizes.gru_hidden,
        position_grad=sizes.position_grad,
        integrator=sizes.integrator,
        transition=sizes.transition,
        conserve_momentum=sizes.conserve_momentum,
        relax_iterations=sizes.relax_iterations,
        viscosity_substeps=sizes.viscosity_substeps,
        antisymmetric=sizes.antisymmetric,
        velocity_input=sizes.velocity_input,
        **model_fields,
    )
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return TrainConfig(paths, preset, sizes, model, window[0], window[1], seed, device)


class StageATrainer:
    """Setup, step and state of one run (see the module docstring)."""

    def __init__(self, run: Path, config: TrainConfig, warm: bool = True):
        """``warm=False``: skip the warm start (``config.sizes.init``), for a trainer whose
        weights a checkpoint is about to replace."""
        self.run = Path(run)
        self.config = config
        self.rank, self.world = _dist()
        if config.device.startswith("cuda") and self.world > 1:
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        else:
            self.device = torch.device(config.device)
        if config.model.kind == "constant_velocity":
            raise ConfigError("the constant-velocity baseline has nothing to train")
        if config.model.kind == "mpm":
            raise ConfigError(
                "the MPM has no weights to train; fit its viscosity with learn --method pacnerf"
            )
        if config.sizes.batch_size % self.world:
            raise ConfigError(
                f"the batch of {config.sizes.batch_size} windows does not split over "
                f"{self.world} processes; choose --batch-size as a multiple of {self.world}"
            )
        self.data = ParticleWindows(
            config.data,
            k=config.window_in,
            m=config.window_out + config.sizes.pushforward,
            max_start=0 if config.sizes.late_share else config.sizes.max_start,
        )
        self._weights = None
        if config.sizes.scene_draw == "log_viscosity":
            self._weights = self.data.log_viscosity_weights()
        if config.sizes.late_share:
            self._weights = late_share_weights(
                self.data, config.sizes.max_start, config.sizes.late_share, self._weights
            )
        r = _dataset_radius(self.data)
        if not config.model.fits_radius(r):
            raise DatasetError(
                f"{config.data[0]}: particle radius {r:g} m, but the model was built for "
                f"{config.model.particle_radius:g} m; train on data of that radius or start "
                "a new run on this dataset"
            )
        with torch.random.fork_rng(devices=[]):  # seeded initial weights, global RNG untouched
            torch.manual_seed(config.seed)
            self.model: Simulator = build_simulator(config.model)
            if config.sizes.init and warm:
                warm_start(self.model, config.sizes.init)
            if config.sizes.latent_std and warm:
                narrow_latents(self.model, config.sizes.latent_std)
            self.model.to(self.device)
        if config.sizes.freeze_transition and not hasattr(self.model, "transition"):
            raise ConfigError(f"a {config.model.kind} model has no transition network to freeze")
        if config.sizes.freeze_transition and self.world > 1:
            raise ConfigError(
                "--freeze-transition runs in one process; train without torchrun or without it"
            )
        self.net = self.model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(self.model)
        self.optimizer = torch.optim.Adam(self._param_groups(), lr=config.sizes.lr)
        self.step = 0
        self._saved_at = -1
        self.batch_rng = torch.Generator().manual_seed(config.seed)
        self.latent_rng = torch.Generator(self.device).manual_seed(config.seed + 1 + self.rank)

    def _param_groups(self) -> list[dict]:
        """One group, or with ``latent_lr`` two: the latent chains (encoder, prior,
        posterior) and the rest, each scaled by the schedule from its own rate."""
        s = self.config.sizes
        if not s.latent_lr:
            return [{"params": list(self.model.parameters()), "base": 1.0}]
        if not hasattr(self.model, "posterior"):
            raise ConfigError(f"--latent-lr: a {self.config.model.kind} model has no latents")
        chain = [p for k, p in self.model.named_parameters() if not k.startswith("transition.")]
        rest = [p for k, p in self.model.named_parameters() if k.startswith("transition.")]
        return [
            {"params": chain, "base": s.latent_lr / s.lr},
            {"params": rest, "base": 1.0},
        ]

    # -- learning-rate schedule -----------------------------------------------------
    def lr_at(self, step: int) -> float:
        s = self.config.sizes
        start = int(round(s.decay_start * s.iterations))
        every = max(1, int(round(s.decay_every * s.iterations)))
        halvings = 0 if step < start else 1 + (step - start) // every
        return s.lr * 0.5**halvings

    # -- state ------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "kind": "simulator",
            "model_kind": self.config.model.kind,
            "model_config": self.config.model.to_dict(),
            "train_config": self.config.to_dict(),
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "batch_rng": self.batch_rng.get_state(),
            "latent_rng": self.latent_rng.get_state(),
            "latent_rng_by_rank": self._gather_latent_states(),
            "versions": {"liphys": liphys.__version__, "torch": str(torch.__version__)},
        }

    def load_state(self, ck: dict) -> None:
        if ck["model_kind"] != self.config.model.kind:
            raise ConfigError(
                f"the checkpoint holds a {ck['model_kind']} model, the run a "
                f"{self.config.model.kind} one"
            )
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.step = int(ck["step"])
        self._saved_at = self.step
        self.batch_rng.set_state(ck["batch_rng"])
        by_rank = ck.get("latent_rng_by_rank") or [ck["latent_rng"]]
        if len(by_rank) != self.world:
            raise ConfigError(
                f"the checkpoint was written by {len(by_rank)} processes, this run has "
                f"{self.world}; resume with the same number of processes"
            )
        self.latent_rng.set_state(by_rank[self.rank])

    def _gather_latent_states(self) -> list:
        """Every rank's latent generator state (each rank draws its own noise)."""
        mine = self.latent_rng.get_state()
        if self.world == 1:
            return [mine]
        import torch.distributed as dist

        out = [None] * self.world
        dist.all_gather_object(out, mine)
        return out

    def save(self) -> Path | None:
        """Checkpoint now; every rank must call it (they share their RNG states)."""
        state = self.state()
        self._saved_at = self.step
        if self.rank != 0:
            return None
        return save_step(self.run, self.step, state, KEEP_CHECKPOINTS)

    # -- one iteration ----------------------------------------------------------------
    def draw(self) -> list[dict]:
        """This process's share of the next batch (all ranks draw the same indices)."""
        b = self.config.sizes.batch_size
        if self._weights is None:
            idx = torch.randint(len(self.data), (b,), generator=self.batch_rng).tolist()
        else:
            idx = torch.multinomial(self._weights, b, True, generator=self.batch_rng).tolist()
        sizes, out = self.config.sizes, []
        for j, i in enumerate(idx):
            # Every rank draws every window's augmentation, so the stream stays shared.
            angle = float(torch.rand((), generator=self.batch_rng)) * 2 * math.pi
            noise = None
            if sizes.noise > 0:
                noise = self._noise(self.config.window_in, self.data.n_particles(i))
            flight = None
            if sizes.free_flight > 0:
                u = torch.rand(4, generator=self.batch_rng)
                if float(u[0]) < sizes.free_flight:
                    flight = FLIGHT_LOW + (FLIGHT_HIGH - FLIGHT_LOW) * u[1:]
            if j % self.world != self.rank:
                continue
            s = self.data[i]
            if sizes.rotate:
                s = rotate_window(s, angle)
            if flight is not None:
                first = self.data.first_frame(i)
                if sizes.rotate:
                    first = first @ _about_y(angle).T
                s = free_flight_window(s, first, flight, self.model.gravity.detach().cpu())
            if noise is not None:
                s = dict(s, pos_in=s["pos_in"] + noise[0], vel_in=s["vel_in"] + noise[1])
            out.append(s)
        return out

    def _noise(self, k: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Offsets ``[k, n, 3]`` of a window's given positions and velocities: independent
        per frame (std ``noise``, velocities ``noise / dt``), or a random walk
        (``noise_walk``: steps of std ``noise / sqrt(k)``, positions their running sum,
        velocities each frame's step over dt)."""
        sizes, dt = self.config.sizes, self.config.model.dt
        if sizes.noise_walk:
            steps = torch.randn((k, n, 3), generator=self.batch_rng) * (sizes.noise / k**0.5)
            return steps.cumsum(0), steps / dt
        pos = torch.randn((k, n, 3), generator=self.batch_rng) * sizes.noise
        return pos, torch.randn((k, n, 3), generator=self.batch_rng) * sizes.noise / dt

    def train_step(self) -> dict[str, float]:
        lr = self.lr_at(self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group.get("base", 1.0)  # checkpoints before latent_lr: 1
        if self.config.sizes.freeze_transition:  # no gradient, so Adam leaves them alone
            frozen = self.step < self.config.sizes.freeze_transition
            for p in self.model.transition.parameters():
                p.requires_grad_(not frozen)
        samples = self.draw()
        w = self.pushforward_now()
        keep = w + self.compared_now()
        if keep < self.config.window_out + self.config.sizes.pushforward:
            # compare this iteration's frames after the w rolled out first
            samples = [
                dict(s, pos_out=s["pos_out"][:keep], vel_out=s["vel_out"][:keep]) for s in samples
            ]
        t0 = time.perf_counter()
        self.model.train()
        terms = self.net(samples, self.latent_rng, **({"pushforward": w} if w else {}))
        total = terms["total"]
        values = {k: float(v.detach()) for k, v in terms.items()}
        if not self._all_finite(values["total"]):
            self._stop(f"the loss is not finite ({_fmt(values)})", samples)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if not all(bool(torch.isfinite(g).all()) for g in grads):
            self._stop(f"a gradient is not finite (loss {_fmt(values)})", samples)
        self.optimizer.step()
        self.step += 1
        return {
            "step": self.step,
            "lr": lr,
            "windows": len(samples),
            "particles": sum(int(s["pos_in"].shape[1]) for s in samples),
            "seconds": time.perf_counter() - t0,
            "pushforward": w,
            **values,
        }

    def log_fields(self) -> tuple[str, ...]:
        """``log.csv``'s columns: ``LOG_FIELDS`` and the loss terms this run's config adds
        (the speed term, the latent-supervision terms), each as the loss returns it."""
        m = self.config.model
        extra = {
            "energy": m.energy_weight,
            "latent_viscosity": m.latent_supervision,
            "latent_viscosity_prior": m.latent_supervision_prior,
            "one_step": m.one_step_weight,
        }
        return LOG_FIELDS + tuple(k for k, w in extra.items() if w)

    def compared_now(self) -> int:
        """The predicted frames compared at this step: the window's, or the part of
        ``compare_schedule`` the step falls in (parts are shares of the run's
        iterations, so a resume that extends the run stretches them, as it does the
        learning-rate schedule)."""
        sched = self.config.sizes.compare_schedule
        if not sched:
            return self.config.window_out
        part = self.step * len(sched) // max(self.config.sizes.iterations, 1)
        return sched[min(part, len(sched) - 1)]

    def pushforward_now(self) -> int:
        """This iteration's pushforward: the preset's, or under ``pushforward_draw
        uniform`` a number from 0 to it drawn from the batch stream (so a resumed run
        draws the same ones)."""
        sizes = self.config.sizes
        if not sizes.pushforward or sizes.pushforward_draw == "fixed":
            return sizes.pushforward
        return int(torch.randint(sizes.pushforward + 1, (), generator=self.batch_rng))

    def _all_finite(self, value: float) -> bool:
        """Whether the loss is finite on every rank (all ranks stop together)."""
        ok = math.isfinite(value)
        if self.world == 1:
            return ok
        import torch.distributed as dist

        flag = torch.tensor([1.0 if ok else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return bool(flag.item() > 0)

    def _stop(self, what: str, samples: list[dict]) -> None:
        last = latest_checkpoint(self.run)
        where = f"{last} (step {load_checkpoint(last)['step']})" if last else "none yet"
        scenes = ", ".join(f"{s['scene']}@{s['start']}" for s in samples)
        raise TrainingError(
            f"stopped at iteration {self.step + 1}: {what}. Windows: {scenes}. "
            f"The last good checkpoint is {where}; check those scenes for NaN or inf "
            "(liphys info), or start again with a lower learning rate (--lr)."
        )

    # -- the loop -----------------------------------------------------------------------
    def fit(self, progress: bool = True, until: int | None = None) -> Path:
        """Train to ``sizes.iterations`` (or stop early at step ``until``)."""
        sizes = self.config.sizes
        end = sizes.iterations if until is None else min(until, sizes.iterations)
        log = self.run / "log.csv"
        fields = self.log_fields()
        first = _first_line(log) if log.exists() else None
        if first == ",".join(LOG_FIELDS):
            fields = LOG_FIELDS  # a log begun before its run's extra terms had columns
        header = ",".join(fields)
        # A kill just after the log was created can leave it without its header line: a
        # log that does not start with the header has no rows worth keeping either.
        new_log = first != header
        if new_log and self.rank == 0:
            log.write_text("")
        bar = tqdm(
            total=sizes.iterations,
            initial=self.step,
            desc=f"stage A {self.config.model.kind}",
            unit="it",
            disable=not progress or self.rank != 0,
            dynamic_ncols=True,
        )
        saved = time.monotonic()
        with open(log if self.rank == 0 else os.devnull, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
            if new_log and self.rank == 0:
                writer.writeheader()
                fh.flush()
            try:
                while self.step < end:
                    row = self.train_step()
                    row.setdefault("kl", "")
                    if self.rank == 0:
                        writer.writerow({k: _cell(v) for k, v in row.items()})
                        fh.flush()
                    bar.update(1)
                    bar.set_postfix(loss=f"{row['total']:.4f}", pos=f"{row['position']:.4f}")
                    # Also every CHECKPOINT_SECONDS of wall time (one process only: the
                    # ranks of a distributed run must take the same decision), so a kill
                    # loses minutes, not the run.
                    late = self.world == 1 and time.monotonic() - saved > CHECKPOINT_SECONDS
                    if self.step % sizes.checkpoint_every == 0 or late:
                        self.save()
                        saved = time.monotonic()
            finally:
                bar.close()
        if self._saved_at != self.step:  # the same decision on every rank
            self.save()
        return latest_checkpoint(self.run)


FLIGHT_LOW = torch.tensor([-2.0, -2.0, -2.0])
FLIGHT_HIGH = torch.tensor([2.0, 3.0, 2.0])
"""m/s: the range of a free-flight window's velocity (``SimulatorPreset.free_flight``):
the training scenes' horizontal velocities, and a body thrown up at up to 3 m/s or
already falling at 2 m/s."""


def late_share_weights(data, max_start: int, share: float, base=None) -> torch.Tensor:
    """Drawing weights over ``data``'s windows (``ParticleWindows`` built without a
    ``max_start``): a share ``1 - share`` of the draws among the windows that start before
    ``max_start`` and ``share`` among all of them, each part weighted by ``base`` (the
    scene draw's weights; None: uniform)."""
    base = torch.ones(len(data), dtype=torch.float64) if base is None else base.double()
    early = torch.tensor([s < max_start for _, _, s in data.items], dtype=torch.float64)
    if not float((base * early).sum()) > 0:
        raise DatasetError(f"no training window starts before --max-start {max_start}")
    return (1.0 - share) * base * early / (base * early).sum() + share * base / base.sum()


def free_flight_window(s: dict, first: torch.Tensor, velocity: torch.Tensor, gravity) -> dict:
    """Window ``s`` (its length, scene and physics) as a free flight with its exact truth:
    the scene's ``first`` frame ``[N, 3]`` moved beside its container along z (a batch
    lays its scenes side by side along x), clear of every wall by twice the container's
    size, and thrown at ``velocity [3]``. Its frames follow
    x0 + v t + g t^2 / 2, its velocities v + g t, and its shape does not change."""
    k, m = int(s["pos_in"].shape[0]), int(s["pos_out"].shape[0])
    box = s["box"].double()
    lo, hi = box.min(0).values, box.max(0).values
    size = float((hi - lo).max())
    x0 = first.double()
    x0 = x0 - x0.mean(0) + (hi + lo) / 2
    x0[:, 2] += float(hi[2] - lo[2]) + 2 * size  # beside the container, no wall near
    t = torch.arange(k + m, dtype=torch.float64)[:, None, None] * float(s["dt"])
    g = torch.as_tensor(gravity, dtype=torch.float64)
    v = velocity.double()
    pos = (x0[None] + v * t + 0.5 * g * t * t).float()
    vel = (v + g * t).expand_as(pos).float().contiguous()
    return dict(s, pos_in=pos[:k], vel_in=vel[:k], pos_out=pos[k:], vel_out=vel[k:],
                start=-1)  # fmt: skip


def _about_y(angle: float) -> torch.Tensor:
    c, n = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, n], [0.0, 1.0, 0.0], [-n, 0.0, c]])


def rotate_window(s: dict, angle: float) -> dict:
    """A training window rotated about the vertical (y) axis, container included."""
    rot = _about_y(angle)
    out = dict(s)
    for k in ("pos_in", "vel_in", "pos_out", "vel_out", "box", "box_normals"):
        out[k] = s[k].float() @ rot.T
    return out


def warm_start(model: Simulator, init: str) -> None:
    """Initial transition weights: ``dlf`` (the published CConv; latent or Sys-ID inputs
    start at zero weight) or a Sys-ID model (a shipped name such as ``small-sysid``, a
    run folder or a checkpoint), whose transition is copied whole. A probabilistic or
    global-latent model then reads latent dimensions 0 and 1 where the Sys-ID model read
    the viscosity and the density (the other latent dimensions start at zero weight), so
    the latent begins with the physical meaning the Sys-ID model gave those inputs. A
    trained model of the model's own kind (``small-cconv`` for a CConv) is copied whole
    (``fine_tune_from``)."""
    if not hasattr(model, "transition"):
        raise ConfigError(f"a {model.config.kind} model has no transition network to warm-start")
    if init == "dlf":
        warm_start_from_dlf(model)
        return
    try:
        source, _ = load_simulator(init)
    except (LiphysError, FileNotFoundError) as e:
        raise ConfigError(
            f"--init {init!r}: choose dlf, none, a Sys-ID model or a model of the same kind "
            f"(a shipped name such as small-sysid, a run folder or a checkpoint); {e}"
        ) from e
    if source.config.kind == model.config.kind:
        fine_tune_from(model, source, init)
    else:
        warm_start_from_sysid(model, source, init)


def warm_start_from_dlf(model) -> None:
    """Load the published CConv into a simulator's transition network (full widths
    32, 64, 64, 3); latent or Sys-ID inputs start at zero weight."""
    net = model.transition.net
    cfg = model.config
    if cfg.kind in GRAPH_NETWORKS:
        raise ConfigError(
            f"a {cfg.kind} model has no CConv network for DeepLagrangianFluids' weights; "
            "give --init none"
        )
    if tuple(cfg.channels) != DLF_CHANNELS or cfg.kernel_size != 4:
        raise ConfigError(
            f"a warm start from the DeepLagrangianFluids weights needs transition widths "
            f"{DLF_CHANNELS} and kernel 4, the model has {tuple(cfg.channels)} and "
            f"{cfg.kernel_size}"
        )
    extra = net.conv0_fluid.weight.shape[3] - 1 - cfg.velocity_channels
    columns = input_columns(SimulatorConfig(kind="cconv"), cfg, 0) + [None] * extra
    state = remap_fluid_inputs(dlf_state_dict(dlf_weights_path()), columns)
    net.load_state_dict(to_antisymmetric(state, net))


def _same_steps(cfg: SimulatorConfig, src: SimulatorConfig) -> bool:
    """Whether a trained transition's steps mean the same in ``cfg``: the same particle
    radius, neighbourhood in radii and time step."""
    return (
        cfg.fits_radius(src.particle_radius)
        and abs(cfg.radius_scale - src.radius_scale) < 1e-9
        and abs(cfg.dt - src.dt) < 1e-9
    )


def _same_integrator(cfg: SimulatorConfig, src: SimulatorConfig, name: str) -> None:
    """Refuse a warm start whose network learned another step (``integrator``): it adds
    what its own step left out, which is wrong under the other one."""
    if cfg.integrator != src.integrator:
        raise ConfigError(
            f"--init {name} was trained with --integrator {src.integrator}, this run has "
            f"--integrator {cfg.integrator}; give --integrator {src.integrator} (its network "
            "learned to correct that step)"
        )


def fine_tune_from(model: Simulator, source: Simulator, name: str = "the source") -> None:
    """Start ``model`` as a trained model of the same kind and architecture, every weight
    copied (its transition, encoder and both chains): a fine-tune on other data."""
    cfg, src = model.config, source.config
    _same_integrator(cfg, src, name)
    mine, theirs = model.state_dict(), dict(source.state_dict())
    pre = "transition.net."
    net = {k[len(pre) :]: v for k, v in theirs.items() if k.startswith(pre)}
    if src.velocity_input != cfg.velocity_input and cfg.kind in GRAPH_NETWORKS:
        raise ConfigError(
            f"--init {name}: a {cfg.kind} network's velocity inputs cannot be remapped; "
            f"give --velocity-input {src.velocity_input}"
        )
    if src.velocity_input != cfg.velocity_input:  # e.g. absolute -> relative
        extra = net["dense0.weight"].shape[1] - 1 - src.velocity_channels
        net = remap_fluid_inputs(net, input_columns(src, cfg, extra))
    net = to_antisymmetric(net, model.transition.net)  # e.g. a CConv last block -> DMCF's
    theirs = {k: v for k, v in theirs.items() if not k.startswith(pre)}
    theirs.update({f"{pre}{k}": v for k, v in net.items()})
    shapes = {k: tuple(v.shape) for k, v in mine.items()}
    if not _same_steps(cfg, src) or shapes != {k: tuple(v.shape) for k, v in theirs.items()}:
        raise ConfigError(
            f"--init {name}: a {src.kind} model of particle radius {src.particle_radius:g} m "
            f"(dt {src.dt:g} s) whose weights do not fit this {cfg.kind} model at "
            f"{cfg.particle_radius:g} m (dt {cfg.dt:g} s); give the same preset and widths it "
            "was trained with"
        )
    model.load_state_dict({k: v.detach().clone() for k, v in theirs.items()})


def narrow_latents(model: Simulator, std: float) -> None:
    """Start the prior's and the posterior's latents as the constant N(0, std^2): their
    heads' weights are zeroed, the mean biases set to 0 and the std biases to the
    softplus inverse of ``std`` (``SimulatorPreset.latent_std``)."""
    heads = [getattr(model, k, None) for k in ("prior", "posterior")]
    if any(h is None for h in heads):
        raise ConfigError(f"--latent-std: a {model.config.kind} model has no latents")
    raw = raw_for_std(std)
    ld = model.config.latent_dim
    with torch.no_grad():
        for chain in heads:
            chain.head.weight.zero_()
            chain.head.bias[:ld] = 0.0
            chain.head.bias[ld:] = raw


SYSID_LATENT_DIMS = (0, 1)
"""The latent dimensions a Sys-ID warm start gives the viscosity's and the density's
input weights."""


def warm_start_from_sysid(model: Simulator, source: Simulator, name: str = "the source") -> None:
    """Copy a Sys-ID model's transition into ``model``'s (see ``warm_start``)."""
    cfg, src = model.config, source.config
    if src.kind != "sysid":
        raise ConfigError(
            f"--init {name}: a warm start from a trained model needs a Sys-ID model "
            f"(its viscosity and density inputs become latent dimensions); it is {src.kind!r}"
        )
    if cfg.kind not in ("probabilistic", "global_latent", "sysid"):
        raise ConfigError(
            f"--init {name}: a {cfg.kind} model has no inputs for the Sys-ID model's viscosity "
            "and density; warm-start a probabilistic, global_latent or sysid model"
        )
    _same_integrator(cfg, src, name)
    same = (
        tuple(cfg.channels) == tuple(src.channels)
        and cfg.kernel_size == src.kernel_size
        and _same_steps(cfg, src)
    )
    if not same:
        raise ConfigError(
            f"--init {name}: its transition (widths {tuple(src.channels)}, kernel "
            f"{src.kernel_size}, particle radius {src.particle_radius:g} m, dt {src.dt:g} s) "
            f"does not match the model's ({tuple(cfg.channels)}, {cfg.kernel_size}, "
            f"{cfg.particle_radius:g} m, {cfg.dt:g} s)"
        )
    state = {k: v.detach().clone() for k, v in source.transition.net.state_dict().items()}
    base = 1 + cfg.velocity_channels
    if cfg.kind == "sysid":
        columns = input_columns(src, cfg, 2)
    else:  # the Sys-ID model's viscosity and density inputs become latent dimensions
        extra = model.transition.net.conv0_fluid.weight.shape[3] - base
        sysid = input_columns(src, cfg, 2)[base:]
        columns = input_columns(src, cfg, 0) + [None] * extra
        for j, dim in enumerate(SYSID_LATENT_DIMS[:extra]):
            columns[base + dim] = sysid[j]
    state = remap_fluid_inputs(state, columns)
    model.transition.net.load_state_dict(to_antisymmetric(state, model.transition.net))


def _fmt(values: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in values.items())


def _cell(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def _run_info(config: TrainConfig) -> dict:
    files = []
    for p in config.data:
        st = Path(p).stat()
        manifest = Path(p).parent / "dataset.json"
        files.append(
            {
                "path": p,
                "bytes": st.st_size,
                "dataset": json.loads(manifest.read_text()) if manifest.is_file() else None,
            }
        )
    return {
        "stage": "A",
        "config": config.to_dict(),
        "data_files": files,
        "versions": {
            "liphys": liphys.__version__,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
    }


def train_simulator(
    run, config: TrainConfig, progress: bool = True, until: int | None = None
) -> Path:
    """Start a run folder with ``config`` and train; returns the last checkpoint.
    A folder that already holds a run is refused (use ``resume``). ``until`` stops at
    that step, as an interruption would."""
    run = Path(run)
    if (run / "config.json").exists():
        raise ConfigError(
            f"{run} already holds a run; resume it (liphys train simulator --resume {run}) "
            "or choose another --out"
        )
    return _start(run, config, progress, until)


def start_or_resume(run, config: TrainConfig, progress: bool = True) -> Path:
    """What ``liphys train simulator --out RUN ...`` does: a new folder starts a run; a
    folder holding a run with the same config goes on with it (so the same command
    run again after a kill resumes); one with another config is refused, naming the
    differences."""
    run = Path(run)
    if not (run / "config.json").exists():
        return _start(run, config, progress, None)
    if latest_checkpoint(run) is None:  # nothing saved yet
        try:
            saved = read_run_config(run).get("config", {})
        except (LiphysError, ValueError):
            saved = {}
        if not run_differences(saved, config.to_dict(), _field_defaults()):
            return resume(run, progress=progress)  # the same run, killed before a checkpoint
        # another command on a run that saved nothing: the corrected command replaces it
        (run / "log.csv").unlink(missing_ok=True)
        return _start(run, config, progress, None)
    refuse_other_run(
        run,
        read_run_config(run).get("config", {}),
        config.to_dict(),
        "run",
        f"resume that run with liphys train simulator --resume {run}",
        _field_defaults(),
    )
    return resume(run, progress=progress)


def _field_defaults() -> dict:
    """What a run saved before a preset or model field existed ran with."""
    return {"sizes": field_defaults(SimulatorPreset), "model": field_defaults(SimulatorConfig)}


def _start(run: Path, config: TrainConfig, progress: bool, until: int | None) -> Path:
    rank, world = _dist()
    if world > 1:  # every rank has looked before rank 0 writes
        import torch.distributed as dist

        dist.barrier()
    # Every check and the warm start come first: a command that fails them leaves
    # nothing behind that a corrected command would be refused for.
    trainer = StageATrainer(run, config)
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", _run_info(config))
    if world > 1:  # the folder exists before any rank trains
        dist.barrier()
    return trainer.fit(progress, until)


def _first_line(path: Path) -> str:
    with path.open() as fh:
        return fh.readline().rstrip("\r\n")


def _truncate_log(log: Path, step: int) -> None:
    """Drop log rows after ``step``: iterations past the checkpoint are redone."""
    if not log.exists():
        return
    lines = log.read_text().splitlines(keepends=True)

    def kept(line: str) -> bool:  # a row torn by a kill does not parse: drop it
        head = line.split(",", 1)[0]
        return head.isdigit() and int(head) <= step and line.endswith("\n")

    keep = lines[:1] + [ln for ln in lines[1:] if kept(ln)]
    if len(keep) != len(lines):
        write_bytes_atomic(log, "".join(keep).encode())


def resume(run, iterations: int | None = None, progress: bool = True) -> Path:
    """Go on with a run from its newest checkpoint. ``iterations`` changes the run's
    length, and with it the learning-rate schedule from here on."""
    run = Path(run)
    info = read_run_config(run)
    config = TrainConfig.from_dict(info["config"])
    if iterations is not None:
        config = replace(config, sizes=replace(config.sizes, iterations=iterations))
    last = latest_checkpoint(run)
    # A checkpoint replaces every weight: the warm start's source is not read again, so a
    # run resumes even where that source (a Sys-ID run folder) has moved.
    trainer = StageATrainer(run, config, warm=last is None)
    if last is not None:
        trainer.load_state(load_checkpoint(last, kind="simulator"))
    if trainer.rank == 0:
        _truncate_log(run / "log.csv", trainer.step)
    if iterations is not None and trainer.rank == 0:
        info["config"] = config.to_dict()
        write_json_atomic(run / "config.json", info)
    return trainer.fit(progress)
