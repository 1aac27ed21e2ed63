"""A simulator's architecture: ``SimulatorConfig`` and the choices it names. Torch-free,
so that building the command line (whose ``train simulator`` flags come from these
fields) does not load torch."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from liphys.errors import ConfigError

KINDS = (
    "probabilistic", "global_latent", "cconv", "sysid", "constant_velocity", "dpinet", "tie",
    "dmcf", "mpm",
)  # fmt: skip
"""Simulator kinds (``train simulator --model``). ``dpinet``, ``tie`` and ``dmcf`` are
Table 2's network baselines (issue 27): deterministic, like ``cconv``, with the
transition network of DPI-Net, TIE, or CConv ending in DMCF's antisymmetric layer.
``mpm`` is PAC-NeRF's simulator, a differentiable MLS-MPM with no weights
(``models.mpm``): nothing to train, its viscosity fitted by ``learn --method pacnerf``."""
VISCOSITY_READERS = ("sysid", "mpm")
"""The kinds that take each particle's viscosity as given (a Sys-ID model, the MPM): the
ones whose ν the Sys-ID fit and ``identify_viscosity`` search."""
BASELINE_NETWORKS = ("dpinet", "tie", "dmcf")
"""Table 2's network baselines (no viscosity input, no latent)."""
GRAPH_NETWORKS = ("dpinet", "tie")
"""The kinds whose transition network is not a CConv network (``models.networks``): no
DeepLagrangianFluids weights, no antisymmetric last layer, no velocity-input remapping."""

TRANSITIONS = ("cconv", "sph_viscosity")
"""What moves particles besides gravity before the network's correction
(``SimulatorConfig.transition``)."""

INTEGRATORS = ("dlf", "ballistic")
"""How a transition moves particles before the network's correction and what it calls
their velocity (``SimulatorConfig.integrator``)."""

VELOCITY_INPUTS = ("absolute", "relative")
"""What the transition network is told of the velocities (``SimulatorConfig.velocity_input``)."""


LOSS_FIELDS = (
    "beta", "kl_floor", "burn_in", "energy_weight", "latent_supervision",
    "latent_supervision_prior", "latent_viscosity_given", "one_step_weight", "one_step_frames",
)  # fmt: skip
"""The ``SimulatorConfig`` fields that set the training loss, which ``train simulator``
takes as flags and ``stages.make_config`` by name."""


@dataclass(frozen=True)
class SimulatorConfig:
    """Everything that fixes a simulator's architecture; saved in every checkpoint."""

    kind: str = "probabilistic"
    """One of ``KINDS``."""
    particle_radius: float = 0.025
    """Fluid particle radius the model is built for, m; data must match."""
    radius_scale: float = 4.5
    """Neighbourhood radius in particle radii (Table 7: 4.5)."""
    dt: float = 0.02
    """Time between frames, s."""
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    """m/s^2, y up as in the datasets."""
    channels: tuple[int, ...] = (32, 64, 64, 3)
    """Transition network block widths (4 CConv blocks; last is the correction)."""
    encoder_channels: tuple[int, ...] = (32, 64, 64)
    """Shared feature encoder block widths (3 CConv blocks)."""
    latent_dim: int = 8
    """Gaussian latent dimension (Table 7: 8)."""
    gru_hidden: int = 64
    """Hidden size of the prior and posterior GRUs (one layer each)."""
    kernel_size: int = 4
    """CConv kernel resolution per axis."""
    correction_scale: float = 1.0 / 128
    """Scale of the transition's output (DeepLagrangianFluids)."""
    gamma: float = 0.5
    """Exponent of the position error (Eq. 2)."""
    beta: float = 0.1
    """Weight of the KL term (Eq. 2)."""
    kl_floor: float = 0.0
    """Free bits: the KL term (nats per particle and step, averaged over the batch) is
    not pushed below this, so the posterior is not driven onto the prior before the
    transition has learned to read the latent (0: Eq. 2 as written)."""
    burn_in: int = 0
    """Training: the first ``burn_in`` given frames of a window are read by the prior and
    posterior chains without gradient and without KL terms, so the chains start the
    window with a longer history (the paper's posterior reads x_{1:t}) at the cost of
    forward passes only (0: every given frame is trained on)."""
    energy_weight: float = 0.0
    """Training: weight of a term on each scene's speed over the compared frames,
    |s_pred - s_true| in m/s, where s is the root mean square over the scene's particles
    of the step's finite-difference velocity. A model that loses energy in a splash then
    pays for it as a whole, even where each particle's own path cannot be predicted and
    the position error alone rewards an average that moves less (0: Eq. 2 alone)."""
    one_step_weight: float = 0.0
    """Training, a deterministic model (``cconv``, ``sysid``, Table 2's network
    baselines): weight of a term on single steps from the truth, beside the window's
    rollout loss. The window's true frames at ``one_step_frames`` evenly spaced places
    (the last given frame first) are each stepped once, all in one batched call, and the
    step compared with the next true frame by Eq. 2's position error. A model trained on
    its own drifted states (``pushforward``) and on long windows learns to pull a drifted
    fluid back, which costs its step from a true state (Table 2's d_t+1); this term asks
    for that step directly (0: the rollout loss alone)."""
    one_step_frames: int = 4
    """Training, with ``one_step_weight``: how many of the window's frames are each stepped
    once for that term (the last given frame and the loaded predicted frames but the last,
    evenly spaced, without repeats: at most as many as the predicted frames loaded). With
    input noise the last given frame is noisy, and the first predicted frame's velocity
    carries that noise, as the rollout's second step does; the targets are the truth."""
    latent_supervision: float = 0.0
    """Training, a latent model whose transition reads viscosity from latent dimension 0
    (``sph_viscosity``): weight of a term that tells that dimension the scene's true ν.
    The term is the squared error in log10 ν of the drawn latent's dimension 0, decoded
    as the transition decodes it, over every particle and compared frame. Without it the
    latent need not read the ν it applies, and the network learns to give the fluid its
    viscosity some other way; with it the latent applies the truth's ν, as a Sys-ID
    model's input does (0: Eq. 2 alone, the paper's unsupervised latent)."""
    latent_supervision_prior: float = 0.0
    """Training, as ``latent_supervision``: weight of the same term on the prior's means
    at each compared frame (after the given frames and the model's own predictions, as a
    rollout reads them), where ``latent_supervision`` is on the posterior's draw. With
    free bits (``kl_floor``) the KL term stops pulling the prior onto the posterior once
    it is under the floor, so the posterior may read the fluid while the prior, which a
    rollout uses, does not; this term asks the prior itself (0: none)."""
    latent_viscosity_given: bool = False
    """Training, with ``latent_supervision``: the transition reads latent dimension 0 as
    the scene's true ν (a Sys-ID model's input) instead of the posterior's draw, so it
    learns to respond to that dimension as viscosity from the first iteration; the chains
    learn to read it through the supervision term, and a rollout reads it from the prior
    as before (False: the posterior's draw, Eq. 2)."""
    neighbor_scale: float = 40.0
    """c of w_i = exp(-n_i / c): about the mean neighbour count at 4.5 radii."""
    viscosity_range: tuple[float, float] = (0.01, 0.4)
    """Sys-ID: viscosity is mapped from this range to [-1, 1]."""
    density_range: tuple[float, float] = (500.0, 2000.0)
    """Sys-ID: density is mapped from this range to [-1, 1]."""
    viscosity_max: float | None = None
    """The highest ν the ``sph_viscosity`` transition applies (None: the top of
    ``viscosity_range``). Above the range the Standard term extrapolates and the network
    reads its input past 1. A latent model's dimension 0 is not tied to the truth's ν in
    training, and may need more than the range to act as the thickest fluids:
    ``learn``'s Stage B sets this from ``StageBConfig.viscosity_headroom``."""
    fixed_properties: tuple[float, float] | None = None
    """Sys-ID: the viscosity and density every particle is given whatever the scene
    says (fitted to a video by the Sys-ID baseline of ``liphys learn``); None: the
    scene's own."""
    backend: str = "auto"
    """CConv backend (see ``liphys.ops.ContinuousConv``)."""
    position_grad: bool = True
    """Whether gradients flow through the neighbourhood geometry of the positions a
    step starts from (off: as DeepLagrangianFluids trains; the correction still adds
    to the positions, so the loss of step k reaches step k-1 through them)."""
    transition: str = "cconv"
    """``cconv``: the paper's transition, gravity and then the CConv network's correction.
    ``sph_viscosity``: SPlisHSPlasH's Standard viscosity term (``models.sph_viscosity``, a
    backward-Euler step) acts on the velocity after gravity, before the move and the
    network, with each particle's ν read from the first extra input mapped back from
    [-1, 1] onto ``viscosity_range`` (clamped): a Sys-ID model's true ν, a latent model's
    ν_i = g(z_i) from latent dimension 0, so that dimension acts as viscosity by
    construction (and a Sys-ID warm start wires it to where the Sys-ID model read ν)."""
    conserve_momentum: bool = False
    """Remove from the network's correction the linear and angular momentum change of
    every fluid body that no wall reaches (``models.momentum``): internal forces cannot
    move a free body's centre of mass off its parabola or spin it."""
    integrator: str = "dlf"
    """``dlf``: DeepLagrangianFluids' step, p' = p + dt (v + v')/2 with v' = v + g dt, the
    new velocity the finite difference (p'' - p)/dt; with finite-difference velocities a
    free body falls only half of g dt^2 a step more than it did the step before, and the
    network must learn the other half. ``ballistic``: the same move, but the velocity of
    a frame is (p_t - p_{t-1})/dt + g dt/2, the end velocity of a step under gravity
    alone, in training, rollout and every given frame after the first; a free body
    then follows its parabola exactly with a zero correction."""
    antisymmetric: bool = False
    """The transition network's last block is DMCF's antisymmetric continuous
    convolution (``models.cconv_net.AntisymmetricConv``, Prantl et al. 2022) instead of a
    CConv plus a dense layer: what particle j adds to i's correction is minus what i adds
    to j's, so a body no wall reaches keeps its momentum by construction."""
    viscosity_substeps: int = 1
    """``sph_viscosity``: backward-Euler steps of dt / K a frame for the viscosity term
    (K = 1: one step of dt). One step of dt damps a velocity mode of rate λ by 1 / (1 + λ
    dt), where the solver's many small steps damp it by about exp(-λ dt): for the bulk
    modes of a thick fluid (λ dt of a few at ν 0.4) one step damps several times less than
    the truth, and the network has to make up the rest. K steps damp by (1 + λ dt / K)^-K,
    closer to exp(-λ dt) (issue 24's response ratio)."""
    relax_iterations: int = 0
    """Density-relaxation iterations after the network's correction (``models.relax``,
    after Neural SPH): particles a learned step packed closer than the data's rest
    spacing are pushed apart, pairwise and equal and opposite, so no centre of mass moves
    and an uncompressed body is left as it is (0: none, the paper's transition)."""
    mpm_sound_speed: float = 20.0
    """``mpm``: the speed of sound c in a fluid of water's density, m/s: the bulk modulus
    is kappa = 1000 kg/m^3 c^2 and the pressure kappa (1/J - 1), so a fluid of density rho
    has the sound speed c sqrt(1000 / rho). The DFSPH truth is nearly incompressible; at
    20 m/s a fluid falling at 3 m/s compresses by about (3/20)^2."""
    mpm_substeps: int = 16
    """``mpm``: MPM substeps a frame (dt / 16 = 1.25 ms at 50 frames a second, stable at
    r = 0.05 m up to nu 1.6; ``models.mpm.stable_substeps`` gives enough for any radius,
    and ``learn --method pacnerf`` uses it)."""
    prior_learners: int = 1
    """Prior learners ψ of a probabilistic model (Section 5.3): body k of a scene (its
    particles' ``body_index``) draws its latents from learner k, all sharing the one
    transition. Stage A trains one; ``learn --bodies 2`` copies it for a video of two
    fluids and adapts each to its own body."""
    velocity_input: str = "absolute"
    """What the transition network reads of each particle's velocity v_i besides the
    constant 1. ``absolute``: v_i (DeepLagrangianFluids'). ``relative``: v_i - v̄_i and
    γ_i v̄_i, where v̄_i is the mean velocity of the particle's fluid neighbourhood
    (itself included) under the network's window (1 - d²/R²)³, and γ_i ∈ [0, 1] the same
    window summed over the wall particles within reach, capped at 1 (``velocity_features``).
    Where walls are near (γ = 1) the two inputs add up to v_i and the network reads what
    it did before; in a body no wall reaches (γ = 0) it reads velocities relative to the
    neighbourhood only, so a body flying at any speed is corrected as one at rest."""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"unknown simulator kind {self.kind!r}; choose one of {KINDS}")
        if not self.particle_radius > 0:
            raise ConfigError(f"particle radius must be positive, got {self.particle_radius}")
        if not (isinstance(self.burn_in, int) and self.burn_in >= 0):
            raise ConfigError(f"burn_in must be a count of frames >= 0, got {self.burn_in!r}")
        if not self.energy_weight >= 0:
            raise ConfigError(f"energy_weight must be 0 or more, got {self.energy_weight!r}")
        if not self.one_step_weight >= 0:
            raise ConfigError(f"one_step_weight must be 0 or more, got {self.one_step_weight!r}")
        if not (isinstance(self.one_step_frames, int) and self.one_step_frames >= 1):
            raise ConfigError(
                f"one_step_frames must be a count of frames >= 1, got {self.one_step_frames!r}"
            )
        if self.one_step_weight and self.kind in (
            "probabilistic", "global_latent", "mpm", "constant_velocity",
        ):  # fmt: skip
            raise ConfigError(
                f"one_step_weight applies to the deterministic models (cconv, sysid, dpinet, "
                f"tie, dmcf), not to {self.kind!r}; leave --one-step-weight at 0"
            )
        if not self.latent_supervision >= 0:
            raise ConfigError(
                f"latent_supervision must be 0 or more, got {self.latent_supervision!r}"
            )
        if not self.latent_supervision_prior >= 0:
            raise ConfigError(
                f"latent_supervision_prior must be 0 or more, got {self.latent_supervision_prior!r}"
            )
        if (self.latent_supervision or self.latent_supervision_prior) and (
            self.kind not in ("probabilistic", "global_latent")
            or self.transition != "sph_viscosity"
        ):
            raise ConfigError(
                "--latent-supervision tells latent dimension 0 the scene's viscosity; it "
                "needs a latent model (--model probabilistic or global_latent) whose "
                f"transition reads ν from it (--transition sph_viscosity), got --model "
                f"{self.kind} --transition {self.transition}"
            )
        if self.latent_viscosity_given and not (
            self.latent_supervision or self.latent_supervision_prior
        ):
            raise ConfigError(
                "--latent-viscosity-given trains the transition on the true ν in latent "
                "dimension 0, and the chains then learn that dimension only from the "
                "supervision term: give --latent-supervision W (W > 0) with it (or "
                "--latent-supervision-prior W)"
            )
        if not (isinstance(self.viscosity_substeps, int) and self.viscosity_substeps >= 1):
            raise ConfigError(
                f"viscosity_substeps must be a count >= 1, got {self.viscosity_substeps!r}"
            )
        if self.viscosity_substeps > 1 and self.transition != "sph_viscosity":
            raise ConfigError(
                f"--viscosity-substeps {self.viscosity_substeps} sub-steps the viscosity term "
                "of --transition sph_viscosity; this model's transition is "
                f"{self.transition!r}, which has none (give --transition sph_viscosity)"
            )
        if not (isinstance(self.relax_iterations, int) and self.relax_iterations >= 0):
            raise ConfigError(
                f"relax_iterations must be a count >= 0, got {self.relax_iterations!r}"
            )
        if not (isinstance(self.mpm_substeps, int) and self.mpm_substeps >= 1) or not (
            self.mpm_sound_speed > 0
        ):
            raise ConfigError(
                f"the MPM needs mpm_substeps >= 1 and a positive mpm_sound_speed, got "
                f"{self.mpm_substeps!r} and {self.mpm_sound_speed!r}"
            )
        if self.antisymmetric and self.kind in (*GRAPH_NETWORKS, "constant_velocity", "mpm"):
            raise ConfigError(
                f"--antisymmetric is a CConv network's last layer; a {self.kind!r} model has none"
            )
        if self.viscosity_max is not None and (
            self.transition != "sph_viscosity" or not self.viscosity_max >= self.viscosity_range[1]
        ):
            raise ConfigError(
                f"viscosity_max {self.viscosity_max!r} is the top of the viscosity an "
                "sph_viscosity transition applies: give one at or above the viscosity "
                f"range's top {self.viscosity_range[1]}, for such a model only"
            )
        if not (isinstance(self.prior_learners, int) and self.prior_learners >= 1):
            raise ConfigError(f"prior_learners must be >= 1, got {self.prior_learners!r}")
        if self.prior_learners > 1 and self.kind != "probabilistic":
            raise ConfigError(
                f"several prior learners need a probabilistic model's per-particle latents; "
                f"a {self.kind!r} model has no per-particle latents"
            )
        if self.transition not in TRANSITIONS:
            raise ConfigError(
                f"unknown transition {self.transition!r}; choose one of {TRANSITIONS}"
            )
        if self.transition == "sph_viscosity" and self.kind in (
            "cconv",
            "constant_velocity",
            "mpm",
            *BASELINE_NETWORKS,
        ):
            raise ConfigError(
                f"the sph_viscosity transition reads each particle's viscosity from a Sys-ID "
                f"input or a latent; a {self.kind!r} model has neither"
            )
        if self.integrator not in INTEGRATORS:
            raise ConfigError(
                f"unknown integrator {self.integrator!r}; choose one of {INTEGRATORS}"
            )
        if self.velocity_input not in VELOCITY_INPUTS:
            raise ConfigError(
                f"unknown velocity input {self.velocity_input!r}; choose one of {VELOCITY_INPUTS}"
            )
        if self.channels[-1] != 3:
            raise ConfigError(f"the transition's last block must have 3 channels: {self.channels}")
        fp = self.fixed_properties
        if fp is not None and (
            self.kind not in ("sysid", "mpm")
            or len(fp) != 2
            or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in fp)
        ):
            raise ConfigError(
                f"fixed_properties must be (viscosity, density), two positive numbers, on a "
                f"sysid or mpm model; got {fp!r} on a {self.kind!r} one"
            )

    @property
    def radius(self) -> float:
        return self.radius_scale * self.particle_radius

    @property
    def velocity_channels(self) -> int:
        """Input channels the transition network gives the velocity (3 or 6)."""
        return 3 if self.velocity_input == "absolute" else 6

    def fits_radius(self, r: float) -> bool:
        """Whether data of particle radius ``r`` (m) is what the model was built for."""
        return abs(float(r) - self.particle_radius) <= 1e-6 * self.particle_radius

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SimulatorConfig:
        d = dict(d)
        for k in (
            "gravity", "channels", "encoder_channels", "viscosity_range", "density_range",
            "fixed_properties",
        ):  # fmt: skip
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)
