"""Particle simulators of Stage A behind one interface (Section 4.1, Appendix A.2).

Every model is a ``Simulator``: ``loss(samples)`` gives the training terms on a batch of
windows (``ParticleWindows`` items), and ``rollout(samples, n_given, n_steps)``
continues scenes from their first ``n_given`` frames. Internally a rollout is
``begin`` (read the given frames) followed by ``advance`` (one step), so the
deterministic and the probabilistic models share the loop.

* ``ProbabilisticSimulator``: per-particle, per-step Gaussian latents. A shared CConv
  encoder (tanh) reads a state and the previous latent mean; the prior GRU ψ reads the
  encoding of x_{t-1}, the posterior GRU ξ the encoding of the target x_t, each giving
  an 8-dimensional diagonal Gaussian. The transition T_θ (the CConv network with the
  latent as extra input) predicts x_t. Posterior latents in training, prior latents at
  test time; the loss is Eq. 2, position error plus β KL(q || p).
* ``GlobalLatentSimulator``: the ablation of Table 5 (``Global Latent``): one latent
  per scene, from the encodings averaged over the scene's particles, held for the
  whole prediction.
* ``CConvSimulator``: Ummenhofer et al. (2020), no physical parameters;
  ``sysid=True`` adds each particle's viscosity and density as inputs (Sys-ID CConv).
* ``ConstantVelocity``: no learning: constant velocity plus gravity, kept inside the
  container's bounds. The floor of what a learned model must beat.
"""

from __future__ import annotations

import abc
import math
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from liphys.errors import ConfigError
from liphys.models.cconv_net import CConvNet, Neighbourhoods, SceneBatch, VerletNeighbourhoods
from liphys.models.config import (  # noqa: F401 - KINDS re-exported, with the torch-free config
    GRAPH_NETWORKS,
    INTEGRATORS,
    KINDS,
    TRANSITIONS,
    VELOCITY_INPUTS,
    SimulatorConfig,
)

ROLLOUT_SKIN = 0.5
"""Default Verlet skin of a rollout's neighbour lists, in particle radii."""


@dataclass
class RolloutState:
    """What a model carries from step to step: the batch, its recurrent parts, the
    generator its latent samples come from (``None``: torch's default) and the Verlet
    lists its searches reuse (``None``: a fresh search every time)."""

    batch: SceneBatch
    memory: dict = field(default_factory=dict)
    generator: torch.Generator | None = None
    neighbours: VerletNeighbourhoods | None = None

    def search(self, positions: torch.Tensor, radius: float) -> Neighbourhoods:
        if self.neighbours is not None:
            return self.neighbours.search(positions)
        return Neighbourhoods.search(positions, self.batch, radius)


MAX_BATCH_PARTICLES = 120_000
"""Fluid particles of the scenes ``batched_rollout`` runs in one batch."""


def batched_rollout(
    model, items, n_given, n_steps, sample=True, generator=None, clamp=False, progress=None
) -> list[torch.Tensor]:
    """``model.rollout`` over ``items`` in batches of at most ``MAX_BATCH_PARTICLES``
    fluid particles (``progress``: a bar advanced by one per scene)."""
    out, chunk, size = [], [], 0

    def run(chunk):
        return model.rollout(chunk, n_given, n_steps, sample, generator=generator, clamp=clamp)

    for it in items:
        n = int(it["pos"].shape[1])
        if chunk and size + n > MAX_BATCH_PARTICLES:
            out += run(chunk)
            chunk, size = [], 0
        chunk.append(it)
        size += n
        if progress is not None:
            progress.update(1)
    if chunk:
        out += run(chunk)
    return out


def _stack_frames(samples: list[dict], key: str, device) -> torch.Tensor:
    """``[T, N_total, 3]`` from each sample's ``[T, N_b, 3]``."""
    return torch.cat([s[key] for s in samples], 1).float().to(device)


class Simulator(nn.Module, abc.ABC):
    """The interface of every particle simulator; see the module docstring."""

    def __init__(self, config: SimulatorConfig):
        super().__init__()
        self.config = config
        self.register_buffer("gravity", torch.tensor(config.gravity, dtype=torch.float32))

    @property
    def device(self) -> torch.device:
        return self.gravity.device

    def with_config(self, **fields) -> Simulator:
        """The same model with ``fields`` of its ``SimulatorConfig`` replaced, its
        transition reading the new config too; in place, returned for chaining."""
        self.config = replace(self.config, **fields)
        if hasattr(self, "transition"):
            self.transition.config = self.config
        return self

    def with_viscosity_max(self, nu: float | None) -> Simulator:
        """The same model, its transition applying ν up to ``nu``
        (``SimulatorConfig.viscosity_max``); in place, returned for chaining."""
        return self.with_config(viscosity_max=nu)

    @property
    def probabilistic(self) -> bool:
        return False

    def given_velocities(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """The velocities ``[k, N, 3]`` a model reads for the frames ``pos [k, N, 3]``
        whose recorded velocities are ``vel``: those, for the ``dlf`` integrator; for
        ``ballistic``, the first frame's recorded one and then the integrator's own
        definition, (p_t - p_{t-1})/dt + g dt/2, so that given and predicted frames carry
        the same quantity."""
        if self.config.integrator == "dlf" or pos.shape[0] < 2:
            return vel
        dt = self.config.dt
        fd = (pos[1:] - pos[:-1]) / dt + (0.5 * dt) * self.gravity.to(pos.dtype)
        return torch.cat([vel[:1], fd])

    # -- one step ---------------------------------------------------------------
    def begin(self, batch: SceneBatch, pos: torch.Tensor, vel: torch.Tensor) -> RolloutState:
        """Read the given frames ``pos, vel [k, N, 3]``; nothing to read by default."""
        return RolloutState(batch)

    @abc.abstractmethod
    def advance(
        self, state: RolloutState, pos: torch.Tensor, vel: torch.Tensor, sample: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The next ``pos, vel [N, 3]`` from the current ones."""

    # -- rollouts ---------------------------------------------------------------
    @torch.no_grad()
    def rollout(
        self,
        samples: list[dict],
        n_given: int,
        n_steps: int,
        sample: bool = True,
        progress=None,
        generator: torch.Generator | None = None,
        clamp: bool = False,
        skin: float | None = None,
    ) -> list[torch.Tensor]:
        """Continue each scene (items with ``pos, vel [T, N, 3]``) from its first
        ``n_given`` frames for ``n_steps``; per scene ``[n_given + n_steps, N, 3]``
        positions, the given frames copied. ``sample=False`` uses latent means.
        ``clamp`` pushes particles back into the container's bounding box after every
        step (a diagnostic that takes boundary leaks out of the comparison). ``skin``:
        of the Verlet lists the searches reuse, m (default ``ROLLOUT_SKIN`` particle
        radii; 0: search afresh every time). The result does not depend on it."""
        if n_given < 1:
            raise ConfigError("a rollout needs at least one given frame")
        batch = SceneBatch.from_samples(samples, self.config.radius, self.device)
        pos = _stack_frames(samples, "pos", self.device)[:n_given]
        vel = self.given_velocities(pos, _stack_frames(samples, "vel", self.device)[:n_given])
        state = self.begin(batch, pos, vel)
        state.generator = generator
        skin = ROLLOUT_SKIN * self.config.particle_radius if skin is None else float(skin)
        if skin > 0:
            state.neighbours = VerletNeighbourhoods(batch, self.config.radius, skin)
        out = [p for p in pos]
        p, v = pos[-1], vel[-1]
        for _ in range(n_steps):
            p, v = self.advance(state, p, v, sample=sample)
            if clamp:
                p, v = clamp_to_container(batch, p, v, self.config)
            out.append(p)
            if progress is not None:
                progress.update(1)
        traj = torch.stack(out)
        return [t.cpu() for t in torch.split(traj, batch.counts, dim=1)]

    # -- training -----------------------------------------------------------------
    def forward(
        self, samples: list[dict], generator=None, pushforward: int = 0
    ) -> dict[str, torch.Tensor]:
        if pushforward:
            return self.loss(samples, generator, pushforward=pushforward)
        return self.loss(samples, generator)

    @abc.abstractmethod
    def loss(self, samples: list[dict], generator=None) -> dict[str, torch.Tensor]:
        """Loss terms on windows (``pos_in, vel_in [k, N, 3]``, ``pos_out [m, N, 3]``):
        ``total``, ``position`` and, for latent models, ``kl``. Latent samples come
        from ``generator`` (a ``torch.Generator``; default: torch's own). A model that
        takes ``pushforward=W`` first rolls the window out over ``pos_out``'s first ``W``
        frames without gradients and compares only the frames after them."""

    def _window(self, samples: list[dict]):
        cfg = self.config
        for s in samples:
            r = float(s["particle_radius"])
            if not cfg.fits_radius(r):
                raise ConfigError(
                    f"scene {s.get('scene', '?')} has particle radius {r:g} m but the model "
                    f"was built for {cfg.particle_radius:g} m; train a model for this radius "
                    "or use data generated with --radius "
                    f"{cfg.particle_radius:g}"
                )
        crop = [torch.cat([s["pos_in"], s["pos_out"]]) for s in samples]
        batch = SceneBatch.from_samples(samples, cfg.radius, self.device, crop=crop)
        d = self.device
        pos_in = _stack_frames(samples, "pos_in", d)
        vel_in = self.given_velocities(pos_in, _stack_frames(samples, "vel_in", d))
        return batch, pos_in, vel_in, _stack_frames(samples, "pos_out", d)

    def _window_velocities_out(self, samples, pos_in, vel_in, pos_out) -> torch.Tensor:
        """The predicted frames' true velocities, by the integrator's definition."""
        vel_out = _stack_frames(samples, "vel_out", self.device)
        if self.config.integrator == "dlf":
            return vel_out
        k = pos_in.shape[0]
        return self.given_velocities(torch.cat([pos_in, pos_out]), torch.cat([vel_in, vel_out]))[k:]

    def position_error(
        self, pred: torch.Tensor, true: torch.Tensor, n_neighbors: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 2's first term: mean of exp(-n_i / c) |p̂_i - p_i|^γ."""
        cfg = self.config
        dist = torch.sqrt(((pred - true) ** 2).sum(1) + 1e-9)
        w = torch.exp(-n_neighbors.to(pred.dtype) / cfg.neighbor_scale)
        return (w * dist**cfg.gamma).mean()


def speed_error(batch: SceneBatch, prev, pos, true_prev, true, dt: float) -> torch.Tensor:
    """``SimulatorConfig.energy_weight``'s term for one step: the mean over the batch's
    scenes of |s_pred - s_true|, s the rms of (p_t - p_{t-1}) / dt over a scene."""

    def speed(a, b):
        return (batch.scene_mean(((b - a) ** 2).sum(1, keepdim=True)) + 1e-12).sqrt() / dt

    return (speed(prev, pos) - speed(true_prev, true)).abs().mean()


def _with_energy(cfg: SimulatorConfig, pos_loss, energy_terms) -> dict:
    """The loss terms' total, with the speed term where it is weighted."""
    if not cfg.energy_weight:
        return {"total": pos_loss, "position": pos_loss}
    energy = torch.stack(energy_terms).mean()
    return {"total": pos_loss + cfg.energy_weight * energy, "position": pos_loss,
            "energy": energy}  # fmt: skip


def _window(d2: torch.Tensor) -> torch.Tensor:
    """(1 - d²)³ for squared distances in units of the radius, 0 beyond it."""
    return (1.0 - d2).clamp_min(0.0) ** 3


def input_columns(src: SimulatorConfig, dst: SimulatorConfig, extra: int) -> list[int | None]:
    """For a warm start from a network trained as ``src`` into one built as ``dst``: the
    source input channel each of ``dst``'s fluid inputs takes its weights from (the
    ``columns`` of ``cconv_net.remap_fluid_inputs``), for the constant, the velocity and
    the first ``extra`` extra inputs. An absolute velocity's weights go to both relative
    inputs, which add up to it near walls, so the network starts as it was there."""
    if src.velocity_input == "relative" and dst.velocity_input == "absolute":
        raise ConfigError(
            "the warm start's network reads relative velocities and this model absolute "
            "ones; give --velocity-input relative"
        )
    base: list[int | None] = [0, 1, 2, 3]
    if dst.velocity_input == "relative":
        base += [1, 2, 3] if src.velocity_input == "absolute" else [4, 5, 6]
    first = 1 + src.velocity_channels
    return base + [first + k for k in range(extra)]


def velocity_features(
    vel: torch.Tensor, q: torch.Tensor, box: torch.Tensor, nbh: Neighbourhoods, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(v - v̄, γ v̄)`` of ``SimulatorConfig.velocity_input = "relative"``: ``vel [N, 3]``
    at positions ``q [N, 3]`` (with the batch's offsets, as ``box`` is), ``nbh`` the
    step's searches at ``radius``."""
    i, j = nbh.fluid.query_index, nbh.fluid.point_index
    r2 = 1.0 / (radius * radius)
    w = _window(((q[i] - q[j]) ** 2).sum(1) * r2)
    total = torch.ones_like(vel[:, 0]).index_add(0, i, w)
    mean = (vel + torch.zeros_like(vel).index_add(0, i, w[:, None] * vel[j])) / total[:, None]
    bi, bj = nbh.boundary.query_index, nbh.boundary.point_index
    wb = _window(((q[bi] - box[bj]) ** 2).sum(1) * r2)
    gate = torch.zeros_like(vel[:, 0]).index_add(0, bi, wb).clamp_max(1.0)
    return vel - mean, gate[:, None] * mean


class _Transition(nn.Module):
    """T_θ: gravity and the old velocity move the particles, then the CConv network
    corrects the positions; the velocity is the finite difference (Ummenhofer et al.),
    plus g dt/2 for the ``ballistic`` integrator (``SimulatorConfig.integrator``)."""

    def __init__(self, config: SimulatorConfig, extra_channels: int):
        super().__init__()
        self.config = config
        n_in = 1 + config.velocity_channels + extra_channels
        if config.kind in GRAPH_NETWORKS:
            from liphys.models.networks import DPINet, TIENet

            net = DPINet if config.kind == "dpinet" else TIENet
            self.net = net(n_in, config.channels[-1], config.radius)
        else:
            self.net = CConvNet(
                n_in,
                config.channels,
                config.radius,
                config.kernel_size,
                "relu",
                config.backend,
                antisymmetric=config.antisymmetric or config.kind == "dmcf",
            )

    def viscosity(self, extra: torch.Tensor) -> torch.Tensor:
        """ν per particle as the ``sph_viscosity`` transition reads it: the first extra
        input (a Sys-ID unit-scaled ν, or latent dimension 0) mapped onto the range."""
        rng, top = self.config.viscosity_range, self.config.viscosity_max
        hi = 1.0 if top is None else float(to_unit(top, rng))
        return from_unit(extra[:, 0].clamp(-1.0, hi), rng)

    def forward(self, pos, vel, extra, batch: SceneBatch, gravity, state=None):
        """``state``: a ``RolloutState`` whose Verlet lists the search may reuse."""
        dt = self.config.dt
        vel1 = vel + dt * gravity
        if self.config.transition == "sph_viscosity":
            from liphys.models import sph_viscosity as sv

            r = self.config.particle_radius
            ij = sv.pairs(pos, r, batch.offset)
            vel1 = sv.implicit_step(
                pos, vel1, self.viscosity(extra), r, dt, ij,
                substeps=self.config.viscosity_substeps,
            )  # fmt: skip
        pos1 = pos + dt * (vel + vel1) / 2
        if state is not None:
            nbh = state.search(pos1, self.config.radius)
        else:
            nbh = Neighbourhoods.search(pos1, batch, self.config.radius)
        at = pos1 if self.config.position_grad else pos1.detach()
        if self.config.velocity_input == "relative":
            velocity = velocity_features(
                vel1, at + batch.offset, batch.box, nbh, self.config.radius
            )
        else:
            velocity = (vel1,)
        feats = [torch.ones_like(pos1[:, :1]), *velocity]
        if extra is not None:
            feats.append(extra)
        corr = self.net(torch.cat(feats, 1), at, batch, nbh) * self.config.correction_scale
        if self.config.conserve_momentum:
            from liphys.models.momentum import conserve_free_momentum

            corr = conserve_free_momentum(corr, pos1, nbh.fluid, nbh.boundary.counts())
        pos2 = pos1 + corr
        if self.config.relax_iterations:
            from liphys.models.relax import relax

            pos2 = relax(
                pos2, self.config.particle_radius, self.config.relax_iterations, batch.offset
            )
        vel2 = (pos2 - pos) / dt
        if self.config.integrator == "ballistic":
            vel2 = vel2 + (0.5 * dt) * gravity
        return pos2, vel2, nbh.fluid.counts()


def to_unit(x, lo_hi: tuple[float, float]):
    """A physical property mapped from its range ``lo_hi`` onto [-1, 1], as a Sys-ID
    model reads it (and a latent warm-started from one begins to)."""
    lo, hi = lo_hi
    return 2 * (x - lo) / (hi - lo) - 1


def from_unit(u, lo_hi: tuple[float, float]):
    """The inverse of ``to_unit``."""
    lo, hi = lo_hi
    return lo + (u + 1) * (hi - lo) / 2


class CConvSimulator(Simulator):
    """Deterministic CConv (Ummenhofer et al. 2020); with ``kind="sysid"`` each
    particle's viscosity and density are extra inputs; ``dpinet``, ``tie`` and ``dmcf``
    swap the transition's network (``models.networks``, ``AntisymmetricConv``)."""

    def __init__(self, config: SimulatorConfig):
        super().__init__(config)
        self.sysid = config.kind == "sysid"
        self.transition = _Transition(config, 2 if self.sysid else 0)

    def physical_inputs(self, batch: SceneBatch) -> torch.Tensor | None:
        if not self.sysid:
            return None
        cfg = self.config
        nu, rho = batch.viscosity, batch.density
        if cfg.fixed_properties is not None:
            nu, rho = (torch.full_like(batch.viscosity, float(x)) for x in cfg.fixed_properties)
        return torch.stack([to_unit(nu, cfg.viscosity_range), to_unit(rho, cfg.density_range)], 1)

    def advance(self, state, pos, vel, sample=True):
        p, v, _ = self.transition(
            pos, vel, self.physical_inputs(state.batch), state.batch, self.gravity, state
        )
        return p, v

    def loss(self, samples, generator=None, pushforward: int = 0):
        batch, pos_in, vel_in, pos_out = self._window(samples)
        extra = self.physical_inputs(batch)
        p, v = pos_in[-1], vel_in[-1]
        _check_pushforward(pushforward, pos_out.shape[0])
        with torch.no_grad():  # the model's own drifted state (GNS's pushforward trick)
            for _ in range(pushforward):
                p, v, _ = self.transition(p, v, extra, batch, self.gravity)
        terms, energy = [], []
        true_prev = pos_out[pushforward - 1] if pushforward else pos_in[-1]
        for t in range(pushforward, pos_out.shape[0]):
            prev = p
            p, v, n = self.transition(p, v, extra, batch, self.gravity)
            terms.append(self.position_error(p, pos_out[t], n))
            if self.config.energy_weight:
                energy.append(speed_error(batch, prev, p, true_prev, pos_out[t], self.config.dt))
            true_prev = pos_out[t]
        out = _with_energy(self.config, torch.stack(terms).mean(), energy)
        if self.config.one_step_weight:
            out["one_step"] = self.one_step_error(samples, pos_in, vel_in, pos_out)
            out["total"] = out["total"] + self.config.one_step_weight * out["one_step"]
        return out

    def one_step_error(self, samples, pos_in, vel_in, pos_out) -> torch.Tensor:
        """``SimulatorConfig.one_step_weight``'s term: Eq. 2's position error of single
        steps from ``one_step_frames`` of the window's true frames (``pos_in`` then
        ``pos_out``, the velocities by the integrator's definition), taken in one call
        on a batch that holds the window's scenes once for each source frame."""
        cfg = self.config
        k, m = pos_in.shape[0], pos_out.shape[0]
        pos_all = torch.cat([pos_in, pos_out])
        vel_all = torch.cat([vel_in, self._window_velocities_out(samples, pos_in, vel_in, pos_out)])
        sources = one_step_sources(k, m, cfg.one_step_frames)
        frames = [torch.cat([s["pos_in"], s["pos_out"]]) for s in samples]  # each scene once
        crop = [f[[t, t + 1]] for t in sources for f in frames]
        batch = SceneBatch.from_samples(samples * len(sources), cfg.radius, self.device, crop=crop)
        idx = torch.tensor(sources, device=pos_all.device)
        p = pos_all[idx].reshape(-1, 3)
        v = vel_all[idx].reshape(-1, 3)
        target = pos_all[idx + 1].reshape(-1, 3)
        p1, _, n = self.transition(p, v, self.physical_inputs(batch), batch, self.gravity)
        return self.position_error(p1, target, n)


def one_step_sources(given: int, predicted: int, frames: int) -> list[int]:
    """The window's frames (indices into the given then the predicted frames) that
    ``one_step_weight``'s term steps from: ``frames`` of them evenly spaced from the last
    given frame to the last frame that has a next one, without repeats."""
    first, last = given - 1, given + predicted - 2
    if frames == 1 or last == first:
        return [first]
    step = (last - first) / (frames - 1)
    return sorted({first + round(i * step) for i in range(frames)})


def _check_pushforward(pushforward: int, predicted: int) -> int:
    if not 0 <= pushforward < predicted:
        raise ConfigError(
            f"a pushforward of {pushforward} frames leaves none of the window's "
            f"{predicted} predicted frames to compare"
        )
    return pushforward


def clamp_to_container(batch: SceneBatch, pos, vel, config: SimulatorConfig):
    """Positions pushed back into each container's inner bounds (one particle radius
    inside its boundary particles); a clamped velocity component is set to zero."""
    lo = batch.lo[batch.scene_index] + config.particle_radius
    hi = batch.hi[batch.scene_index] - config.particle_radius
    q = torch.maximum(torch.minimum(pos, hi), lo)
    return q, torch.where(q == pos, vel, torch.zeros_like(vel))


class ConstantVelocity(Simulator):
    """p_{t+1} = p_t + dt v_t + dt^2 g / 2, clamped into the container's inner bounds
    (one particle radius inside the boundary particles); nothing to learn."""

    def advance(self, state, pos, vel, sample=True):
        cfg = self.config
        vel1 = vel + cfg.dt * self.gravity
        return clamp_to_container(state.batch, pos + cfg.dt * (vel + vel1) / 2, vel1, cfg)

    def loss(self, samples, generator=None):
        raise ConfigError("the constant-velocity baseline has nothing to train")


STD_FLOOR = 1e-3
"""Every latent std is ``softplus(raw) + STD_FLOOR``."""


def latent_std(raw: torch.Tensor) -> torch.Tensor:
    """A latent's std from its unconstrained value."""
    return nn.functional.softplus(raw) + STD_FLOOR


def raw_for_std(std: float) -> float:
    """The unconstrained value ``latent_std`` maps to ``std`` (just above the floor for a
    ``std`` at or under it)."""
    return math.log(math.expm1(max(std - STD_FLOOR, 1e-6)))


def _gaussian(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, s = raw.chunk(2, -1)
    return mu, latent_std(s)


def kl_diag_gaussians(mu_q, std_q, mu_p, std_p) -> torch.Tensor:
    """KL(N(mu_q, std_q^2) || N(mu_p, std_p^2)) summed over the last axis."""
    var_q, var_p = std_q**2, std_p**2
    kl = torch.log(std_p / std_q) + (var_q + (mu_q - mu_p) ** 2) / (2 * var_p) - 0.5
    return kl.sum(-1)


class _BodyLearner(nn.Module):
    """One more body's prior learner ψ: its encoder and prior GRU."""

    def __init__(self, encoder: nn.Module, prior: nn.Module):
        super().__init__()
        self.encoder, self.prior = encoder, prior


class _LatentGRU(nn.Module):
    """One GRU layer and a head giving a diagonal Gaussian (mean, std)."""

    def __init__(self, in_dim: int, hidden: int, latent: int):
        super().__init__()
        self.hidden = hidden
        self.gru = nn.GRUCell(in_dim, hidden)
        self.head = nn.Linear(hidden, 2 * latent)

    def forward(self, x, h):
        h = self.gru(x, h)
        mu, std = _gaussian(self.head(h))
        return mu, std, h


class ProbabilisticSimulator(Simulator):
    """The probabilistic fluid simulator of Section 4.1 (per-particle latents)."""

    global_latent = False

    def __init__(self, config: SimulatorConfig):
        super().__init__(config)
        ld = config.latent_dim
        self.encoder = self._new_encoder()
        enc = config.encoder_channels[-1]
        self.prior = _LatentGRU(enc, config.gru_hidden, ld)
        self.posterior = _LatentGRU(enc, config.gru_hidden, ld)
        self.transition = _Transition(config, ld)
        # Bodies 1, 2, ... of a scene (Section 5.3): their own copies of ψ, the encoder
        # and the prior GRU; body 0 reads ``encoder`` and ``prior``.
        self.body_learners = nn.ModuleList(
            _BodyLearner(self._new_encoder(), _LatentGRU(enc, config.gru_hidden, ld))
            for _ in range(config.prior_learners - 1)
        )
        self._pinned: float | None = None  # unit-scaled ν for latent dimension 0

    def _new_encoder(self) -> CConvNet:
        c = self.config
        return CConvNet(
            4 + c.latent_dim, c.encoder_channels, c.radius, c.kernel_size, "tanh", c.backend
        )

    def add_prior_learners(self, k: int) -> ProbabilisticSimulator:
        """Give the model ``k`` prior learners in all, each new one a copy of body 0's
        (the paper's "two prior learners with the same initialization"), so that body j of
        a scene draws its latents from learner j. Returns the model."""
        import copy

        if self.global_latent:
            raise ConfigError(
                "a global-latent model has one latent a scene, so it cannot give two bodies "
                "of one scene their own prior learners; use a probabilistic model"
            )
        if not (isinstance(k, int) and k >= self.config.prior_learners):
            raise ConfigError(
                f"the model has {self.config.prior_learners} prior learners; ask for at "
                f"least as many, got {k!r}"
            )
        new = k - self.config.prior_learners
        for _ in range(new):
            self.body_learners.append(
                _BodyLearner(copy.deepcopy(self.encoder), copy.deepcopy(self.prior))
            )
        self.config = replace(self.config, prior_learners=k)
        return self

    def learners(self) -> list[tuple[CConvNet, _LatentGRU]]:
        """Each body's prior learner ψ, ``(encoder, prior GRU)``, body 0 first."""
        return [(self.encoder, self.prior)] + [(b.encoder, b.prior) for b in self.body_learners]

    @property
    def probabilistic(self) -> bool:
        return True

    @property
    def reads_viscosity(self) -> bool:
        """Whether the transition reads a viscosity from latent dimension 0 (the
        ``sph_viscosity`` transition: ν_i = g(z_i))."""
        return self.config.transition == "sph_viscosity"

    @contextmanager
    def pinned_viscosity(self, nu: float):
        """Within it, latent dimension 0 of every latent the transition reads is set to
        what reads as viscosity ``nu`` (the other dimensions as drawn): the latent moved
        until the fluid reads ``nu``. Only for a model that ``reads_viscosity``."""
        if not self.reads_viscosity:
            raise ConfigError(
                "only a model whose transition reads viscosity from its latent (--transition "
                "sph_viscosity) can be pinned to a viscosity"
            )
        self._pinned = float(to_unit(float(nu), self.config.viscosity_range))
        try:
            yield self
        finally:
            self._pinned = None

    def encode(self, pos, vel, mu_prev, batch: SceneBatch, nbh=None, encoder=None):
        """Encoder features of a state and the previous latent mean, ``[N or B, C]``.
        ``nbh``: the state's neighbourhoods, when already searched; ``encoder``: a body's
        own (default: ``self.encoder``)."""
        if self.global_latent:
            mu_prev = mu_prev[batch.scene_index]
        if nbh is None:
            nbh = Neighbourhoods.search(pos, batch, self.config.radius)
        x = torch.cat([torch.ones_like(pos[:, :1]), vel, mu_prev], 1)
        e = torch.tanh((encoder or self.encoder)(x, pos, batch, nbh))
        return batch.scene_mean(e) if self.global_latent else e

    def _zeros(self, batch: SceneBatch, n: int) -> torch.Tensor:
        rows = batch.n_scenes if self.global_latent else sum(batch.counts)
        return torch.zeros(rows, n, device=self.device)

    def _latent_per_particle(self, z, batch):
        return z[batch.scene_index] if self.global_latent else z

    # Recurrence (both chains): GRU step on Enc(x, mean of the chain's last latent).
    def _chain_step(self, chain: _LatentGRU, mem: dict, key: str, pos, vel, batch, nbh=None):
        h, mu_prev = mem[key]
        mu, std, h = chain(self.encode(pos, vel, mu_prev, batch, nbh), h)
        mem[key] = (h, mu)
        return mu, std

    def _prior_step(self, mem: dict, pos, vel, batch, nbh=None):
        """The prior chain's step: ``_chain_step`` of ψ, or, with several prior learners,
        each particle's from its body's learner (every learner reads the whole state, as
        the bodies see each other)."""
        if not len(self.body_learners):
            return self._chain_step(self.prior, mem, "prior", pos, vel, batch, nbh)
        body = self.bodies(batch)
        if nbh is None:
            nbh = Neighbourhoods.search(pos, batch, self.config.radius)
        h, mu_prev = mem["prior"]
        out = None
        for k, (enc, gru) in enumerate(self.learners()):
            if k and not bool((body == k).any()):
                continue
            mu, std, hk = gru(self.encode(pos, vel, mu_prev, batch, nbh, encoder=enc), h)
            if out is None:
                out = (mu, std, hk)
            else:
                m = (body == k)[:, None]
                out = tuple(
                    torch.where(m, new, old) for new, old in zip((mu, std, hk), out, strict=True)
                )
        mu, std, h = out
        mem["prior"] = (h, mu)
        return mu, std

    def bodies(self, batch: SceneBatch) -> torch.Tensor:
        """Each particle's body ``[N]`` (all 0 without ``batch.body``), checked against
        the model's prior learners."""
        n = sum(batch.counts)
        if batch.body is None:
            return torch.zeros(n, dtype=torch.long, device=self.device)
        if n and int(batch.body.min()) < 0:
            raise ConfigError(
                "a scene's body_index does not match its fluid particles; give each particle "
                "its body (0, 1, ...)"
            )
        top = int(batch.body.max()) if n else 0
        if top >= self.config.prior_learners:
            raise ConfigError(
                f"the scene holds {top + 1} fluid bodies, the model {self.config.prior_learners} "
                f"prior learner(s); learn a fluid of as many bodies (liphys learn --bodies "
                f"{top + 1}), or give every particle body_index 0"
            )
        return batch.body.long()

    def begin(self, batch, pos, vel):
        cfg = self.config
        mem = {"prior": (self._zeros(batch, cfg.gru_hidden), self._zeros(batch, cfg.latent_dim))}
        for t in range(pos.shape[0]):
            mem["next"] = self._prior_step(mem, pos[t], vel[t], batch)
        return RolloutState(batch, mem)

    @staticmethod
    def _draw(mu, std, sample: bool, generator=None) -> torch.Tensor:
        if not sample:
            return mu
        eps = torch.randn(std.shape, generator=generator, dtype=std.dtype, device=std.device)
        return mu + std * eps

    def advance(self, state, pos, vel, sample=True):
        mem, b = state.memory, state.batch
        if self.global_latent:
            if "z" not in mem:
                mem["z"] = self._draw(*mem["next"], sample, state.generator)
            z = mem["z"]
        else:
            z = self._draw(*mem["next"], sample, state.generator)
        if self._pinned is not None:
            z = torch.cat([torch.full_like(z[:, :1], self._pinned), z[:, 1:]], 1)
        p, v, _ = self.transition(pos, vel, self._latent_per_particle(z, b), b, self.gravity, state)
        if not self.global_latent:
            nbh = state.search(p, self.config.radius)
            mem["next"] = self._prior_step(mem, p, v, b, nbh)
        return p, v

    def loss(self, samples, generator=None, pushforward: int = 0):
        cfg = self.config
        batch, pos_in, vel_in, pos_out = self._window(samples)
        vel_out = self._window_velocities_out(samples, pos_in, vel_in, pos_out)
        k, m = pos_in.shape[0], pos_out.shape[0]
        w = _check_pushforward(pushforward, m)
        pos_all, vel_all = torch.cat([pos_in, pos_out]), torch.cat([vel_in, vel_out])
        zero_h, zero_z = self._zeros(batch, cfg.gru_hidden), self._zeros(batch, cfg.latent_dim)
        mem = {"prior": (zero_h, zero_z), "post": (zero_h, zero_z)}
        b = cfg.burn_in
        if b >= k:
            raise ConfigError(f"burn_in {b} needs more given frames than that; the window has {k}")
        with torch.no_grad():  # the history before the trained frames: forward passes only
            for t in range(b):
                self._chain_step(self.posterior, mem, "post", pos_all[t], vel_all[t], batch)
                self._prior_step(mem, pos_in[t], vel_in[t], batch)
        # The posterior reads the true frames; the prior reads the given frames and then
        # the model's own predictions, as it will in a rollout.
        q_seq = [None] * b + [
            self._chain_step(self.posterior, mem, "post", pos_all[t], vel_all[t], batch)
            for t in range(b, k + m)
        ]
        p_seq = [None] * b + [
            self._prior_step(mem, pos_in[t], vel_in[t], batch) for t in range(b, k)
        ]
        p, v = pos_in[-1], vel_in[-1]
        pos_terms, energy, told, told_prior = [], [], [], []
        if self.global_latent:
            # One latent per scene: the posterior after the whole window against the
            # prior after the given frames.
            z = self._latent_per_particle(self._draw(*q_seq[-1], True, generator), batch)
            kl = kl_diag_gaussians(*q_seq[-1], *p_seq[-1]).mean()
            if cfg.latent_supervision:
                told.append(self.latent_viscosity_error(z, batch))
            if cfg.latent_supervision_prior:
                prior_mu = self._latent_per_particle(p_seq[-1][0], batch)
                told_prior.append(self.latent_viscosity_error(prior_mu, batch))
            z = self._given_viscosity(z, batch)
            for t in range(m):
                prev = p
                with torch.set_grad_enabled(t >= w and torch.is_grad_enabled()):
                    p, v, n = self.transition(p, v, z, batch, self.gravity)
                if t >= w:
                    pos_terms.append(self.position_error(p, pos_out[t], n))
                    if cfg.energy_weight:
                        true_prev = pos_out[t - 1] if t else pos_in[-1]
                        energy.append(speed_error(batch, prev, p, true_prev, pos_out[t], cfg.dt))
        else:
            kls = [kl_diag_gaussians(*q_seq[t], *p_seq[t - 1]) for t in range(b + 1, k)]
            for t in range(m):
                qm, qs = q_seq[k + t]
                pm, ps = p_seq[-1]
                kls.append(kl_diag_gaussians(qm, qs, pm, ps))
                z = self._draw(qm, qs, True, generator)
                prev = p
                # The first w frames: the model's own drifted state, without gradients.
                with torch.set_grad_enabled(t >= w and torch.is_grad_enabled()):
                    p, v, n = self.transition(
                        p, v, self._given_viscosity(z, batch), batch, self.gravity
                    )
                if t >= w:
                    pos_terms.append(self.position_error(p, pos_out[t], n))
                    if cfg.energy_weight:
                        true_prev = pos_out[t - 1] if t else pos_in[-1]
                        energy.append(speed_error(batch, prev, p, true_prev, pos_out[t], cfg.dt))
                    if cfg.latent_supervision:
                        told.append(self.latent_viscosity_error(z, batch))
                    if cfg.latent_supervision_prior:
                        told_prior.append(self.latent_viscosity_error(pm, batch))
                if t + 1 < m:
                    p_seq.append(self._prior_step(mem, p, v, batch))
            kl = torch.stack([x.mean() for x in kls]).mean()
        terms = _with_energy(cfg, torch.stack(pos_terms).mean(), energy)
        kl_term = kl.clamp_min(cfg.kl_floor) if cfg.kl_floor > 0 else kl
        total = terms["total"] + cfg.beta * kl_term
        if told:
            terms["latent_viscosity"] = torch.stack(told).mean()
            total = total + cfg.latent_supervision * terms["latent_viscosity"]
        if told_prior:
            terms["latent_viscosity_prior"] = torch.stack(told_prior).mean()
            total = total + cfg.latent_supervision_prior * terms["latent_viscosity_prior"]
        return dict(terms, total=total, kl=kl)

    def _given_viscosity(self, z: torch.Tensor, batch: SceneBatch) -> torch.Tensor:
        """``z [N, D]`` per particle with dimension 0 the true ν on the Sys-ID scale where
        ``latent_viscosity_given`` (training only), else ``z``."""
        if not self.config.latent_viscosity_given:
            return z
        told = to_unit(batch.viscosity.to(z.dtype), self.config.viscosity_range)
        return torch.cat([told[:, None], z[:, 1:]], 1)

    def latent_viscosity_error(self, z: torch.Tensor, batch: SceneBatch) -> torch.Tensor:
        """Mean over particles of (log10 ν(z_0) - log10 ν)², ``z [N, D]`` per particle,
        where ν(z_0) is dimension 0 decoded as the transition decodes it but with no
        clamp at the range's ends: a smooth floor at ν 0.002 keeps a gradient everywhere.
        In log space a latent that cannot tell the fluid is drawn to the scenes' geometric
        mean, and a factor 2 costs the same at any ν."""
        nu = batch.viscosity.to(z.dtype)
        linear = from_unit(z[:, 0], self.config.viscosity_range)
        floor = 0.002
        x = linear / floor
        # log(floor · softplus(x)); far below the floor softplus(x) is e^x, whose log is x
        # (so a latent far down the thin side keeps its gradient and no log of 0 is taken)
        log_sp = torch.log(torch.nn.functional.softplus(x.clamp_min(-15.0)))
        log_read = math.log(floor) + torch.where(x > -15.0, log_sp, x)
        return ((log_read / math.log(10.0) - torch.log10(nu)) ** 2).mean()


class GlobalLatentSimulator(ProbabilisticSimulator):
    """Table 5's ``Global Latent``: one latent per scene, held over the prediction."""

    global_latent = True


_CLASSES = {
    "probabilistic": ProbabilisticSimulator,
    "global_latent": GlobalLatentSimulator,
    "cconv": CConvSimulator,
    "sysid": CConvSimulator,
    "constant_velocity": ConstantVelocity,
    "dpinet": CConvSimulator,
    "tie": CConvSimulator,
    "dmcf": CConvSimulator,
}


def build_learned(config: SimulatorConfig) -> Simulator:
    """A model of this module's kinds, freshly initialised (``models.build`` has every kind)."""
    return _CLASSES[config.kind](config)
