"""The stages' settings: Stage A's pushforward draws, ``StageBConfig``, ``StageCConfig``
and the learn presets. Torch-free, so that building the command line (whose ``train``
and ``learn`` flags come from these fields) does not load torch."""

from __future__ import annotations

from dataclasses import dataclass

from liphys.errors import ConfigError

PUSHFORWARD_DRAWS = ("fixed", "uniform")
"""How each Stage A window's pushforward is drawn (``SimulatorPreset.pushforward_draw``)."""
SCENE_DRAWS = ("uniform", "log_viscosity")
"""How Stage A draws its windows from the scenes (``SimulatorPreset.scene_draw``)."""

METHODS = ("ours", "no_stage_b", "neurofluid", "sysid", "pacnerf")
"""``ours``: Stages B and C; ``no_stage_b``: Table 6's "w/o Stage B", the prior learner
fine-tuned on the photometric error alone (Stage C with β = 0, no visual posterior);
``neurofluid``: all of T_θ fine-tuned through the renderer; ``sysid``: a Sys-ID model's
viscosity and density fitted through it; ``pacnerf``: PAC-NeRF's, the viscosity of a
differentiable MLS-MPM (``models.mpm``, at the given simulator's particle radius and
frame time) fitted the way ``sysid`` fits its model's."""
STOP_AFTER = ("initial", "renderer")
"""The stages a ``learn`` call may end after (``--stop-after``)."""

SAMPLINGS = ("random", "relaxed", "lattice")
"""How an estimated first frame's particles fill its occupancy (``initial_state``)."""

DEFAULT_SAMPLING = "lattice"
"""``learn``'s and ``estimate-initial``'s sampling unless ``--sampling`` is given: a
``2 r`` lattice, from which the relaxation- and pushforward-trained models start at rest
(the paper's ``random`` fill starts closer than a rest fluid, and they burst it apart:
docs/studies/identify.md, 2026-12-22)."""

DEFAULT_VISCOSITY_HEADROOM = 3.0
"""Every ``learn`` preset's ``StageBConfig.viscosity_headroom``: a latent that reads
viscosity may apply up to 3 times the range's top (1.2 for the shipped range). On perfect
particles the shipped latent model needs 0.9 to act as the truth's ν 0.4, and through
the five Cuboid videos the ν 0.2 and 0.4 fluids then read apart (0.60 and 0.64) where both
read the range's top before (docs/studies/identify.md, 2026-12-24)."""

PROPERTY_FITS = ("sysid", "pacnerf")
"""The methods whose result is a fixed simulator and the fitted viscosity (and density)."""

LOSSES = ("photometric", "silhouette", "geometry")
"""The observation losses ``learn --loss`` weighs."""

DEFAULT_LOSS = "geometry=1,silhouette=1"
"""The observation losses of every preset's Stages B and C and baselines unless
``--loss`` is given: the mix that identified the benchmark's five fluids best through
video (Sys-ID: Spearman 1.00 on three seeds, every fluid within a factor 2; the
photometric loss alone read ν 0.01 as 0.14; docs/RESULTS.md). It needs no renderer."""


def parse_loss(text: str | dict | None) -> dict[str, float]:
    """``photometric=1,silhouette=0.5`` (or a dict) as ``{name: weight}``: names from
    ``LOSSES``, weights ≥ 0, at least one above 0; a bare name weighs 1. None: the
    photometric loss alone."""
    if text is None or text == "":
        return {"photometric": 1.0}
    items = text.items() if isinstance(text, dict) else (
        (part.split("=", 1) + ["1"])[:2] for part in str(text).split(",") if part.strip()
    )  # fmt: skip
    out = {}
    for name, w in items:
        name = str(name).strip()
        if name not in LOSSES:
            raise ConfigError(f"--loss: no loss {name!r}; choose from {', '.join(LOSSES)}")
        try:
            weight = float(w)
        except ValueError:
            raise ConfigError(f"--loss: {name}={w!r} is not a number") from None
        if not weight >= 0 or weight == float("inf"):
            raise ConfigError(f"--loss: {name}'s weight must be a finite number >= 0, got {w}")
        out[name] = weight
    if not any(w > 0 for w in out.values()):
        raise ConfigError("--loss: give at least one loss a weight above 0")
    return {k: v for k, v in out.items() if v > 0}


GRADIENTS = ("full", "detached", "batched")
"""How Stage B takes its gradients (``StageBConfig.gradients``)."""
LATENT_INITS = ("zero", "prior")
"""Where Stage B's posterior means start (``StageBConfig.latent_init``)."""


@dataclass(frozen=True)
class StageBConfig:
    """Sizes of visual posterior inference (Appendix D.2: Adam at 1e-4, cosine, 100k)."""

    iterations: int = 200
    """Stage B's Adam iterations (the paper: 100k)."""
    lr: float = 1e-4
    """Stage B's initial rate, cosine-annealed to 0 (the paper: 1e-4)."""
    rays_per_frame: int = 512
    """Pixel rays per observed frame and iteration of the photometric loss."""
    eval_rays_per_frame: int = 2048
    """Fixed rays per observed frame on which the photometric error is reported before
    and after the stage (the same rays both times)."""
    gradients: str = "full"
    """Stage B's gradients through the rollout: full (backpropagation through time),
    detached (Algorithm 1: each frame's error reaches its own step's latent only) or
    batched (Algorithm 1 as one batched step over every observed frame: the same
    gradients, faster)."""
    recompute: bool = False
    """Stage B: recompute each step in the backward pass instead of keeping it (less
    memory, the same gradients)."""
    init_std: float = 1.0
    """The visual posterior's initial std (its means start at 0)."""
    seed: int = 0
    checkpoint_every: int = 50
    loss: str = ""
    """A video's observation losses and their weights, as photometric=1,silhouette=1
    (photometric: PhysNeRF's colours on sampled rays; silhouette: the video's alpha
    against Gaussian splats of the particles, every pixel of every view; geometry: the
    Chamfer distance to each frame's visual hull, carved from its masks); for Stages B,
    C and the baselines (empty: the photometric loss alone)."""
    silhouette_size: int = 0
    """Pixels across at which the silhouette loss compares masks (0: ``SILHOUETTE_SIZE``, 64)."""
    fit_velocity: bool = False
    """Also fit the first frame's velocity, one vector for the whole body, from rest (a
    video whose fluid is thrown, not dropped; Stage C then starts from the fitted
    velocity, and ``fluid.json`` records it)."""
    latent_search: bool = False
    """Before Adam, set every particle's latent dimension 0 to the one viscosity reading
    whose rollout (posterior means) fits the observation best, by the Sys-ID search
    (13 log-spaced ν, 7 around the best, a parabola): a global start for the
    per-particle fit; with ``--bodies 2``, then one reading a body, each searched with
    the other held. Only for a model whose latent reads viscosity (``--transition
    sph_viscosity``)."""
    viscosity_headroom: float = 1.0
    """How far above the simulator's viscosity range latent dimension 0 may read, as a
    factor on the range's top: Stage B (and so Stage C and the learned fluid) lets a
    model whose latent reads viscosity apply ν up to it (``SimulatorConfig.viscosity_max``),
    and the latent search covers it. Stage A never ties the latent to the truth's ν, and
    the shipped latent model acts as a fluid about twice as thin as the ν it applies
    (docs/studies/identify.md), so the thickest fluids need more than the range
    (1: the range itself, as before 2026-12-24; every preset: ``DEFAULT_VISCOSITY_HEADROOM``;
    models whose latent reads no viscosity ignore it)."""
    latent_init: str = "zero"
    """Where the posterior's means start. ``zero``: 0, the standard normal's mean.
    ``prior``: each particle's mean of the prior's latent means over the model's own
    rollout from the first frame (no observation; as many frames as are observed), the
    latents the transition reads when nothing is observed, so that a search or a fit
    starts where the transition was trained rather than at 0. Before ``latent_search``,
    which then sets dimension 0; the stage's ``before`` is still measured at 0."""

    frames_per_step: int = 0
    """Observed frames each Stage B iteration compares, drawn at random (0: all of them).
    Each is one batched step from the rollout's state before it (Algorithm 1's update, so
    it needs ``gradients=batched``), and the rollout without gradients that gives those
    states is rerun every ``refresh_every`` iterations: a cheaper iteration."""
    refresh_every: int = 1
    """With ``frames_per_step``: iterations between reruns of the rollout whose states
    the steps start from (a checkpoint falls on a rerun, so a resume matches)."""

    def __post_init__(self):
        parse_loss(self.loss)
        if self.latent_init not in LATENT_INITS:
            raise ConfigError(
                f"latent_init must be one of {LATENT_INITS}, got {self.latent_init!r}"
            )
        if self.gradients not in GRADIENTS:
            raise ConfigError(f"gradients must be one of {GRADIENTS}, got {self.gradients!r}")
        if not self.viscosity_headroom >= 1.0:
            raise ConfigError(
                f"viscosity_headroom {self.viscosity_headroom!r} is a factor on the "
                "viscosity range's top: give 1 (the range itself) or more"
            )
        if self.frames_per_step < 0 or self.refresh_every < 1:
            raise ConfigError(
                f"frames_per_step {self.frames_per_step} and refresh_every "
                f"{self.refresh_every}: give 0 or more frames and 1 or more iterations"
            )
        if self.frames_per_step and self.gradients != "batched":
            raise ConfigError(
                "--b-frames-per-step takes each frame one step from the rollout's state "
                "(Algorithm 1's update): give --gradients batched with it"
            )
        if self.frames_per_step and self.checkpoint_every % self.refresh_every:
            raise ConfigError(
                f"checkpoint_every {self.checkpoint_every} is not a multiple of "
                f"--b-refresh-every {self.refresh_every}, so a resume would start between "
                "two reruns of the rollout; choose a refresh that divides it"
            )
        rays = min(self.rays_per_frame, self.eval_rays_per_frame)
        if self.iterations < 1 or rays < 1 or not self.lr > 0:
            raise ConfigError("Stage B needs iterations, rays per frame and lr above zero")
        if self.checkpoint_every < 1 or not self.init_std > 0:
            raise ConfigError("checkpoint_every and init_std must be positive")


@dataclass(frozen=True)
class StageCConfig:
    """Sizes of prior adaptation (Appendix D.2: Adam at 1e-4, cosine, 50k; β = 0.01)."""

    iterations: int = 100
    """Stage C's Adam iterations (the paper: 50k)."""
    lr: float = 1e-4
    """Stage C's initial rate, cosine-annealed to 0 (the paper: 1e-4). From particles
    (``learn PARTICLES``) the small and demo presets take 1e-2 (``stage_c_particles``)."""
    rays_per_frame: int = 512
    """Pixel rays per observed frame and iteration of the photometric loss."""
    eval_rays_per_frame: int = 2048
    """As ``StageBConfig.eval_rays_per_frame``."""
    beta: float = 0.01
    """Weight of the KL term to Stage B's posterior (the paper: 0.01)."""
    seed: int = 0
    checkpoint_every: int = 50
    loss: str = ""
    """Observation losses and their weights, as in ``StageBConfig.loss``."""
    silhouette_size: int = 0
    """As ``StageBConfig.silhouette_size``."""

    def __post_init__(self):
        parse_loss(self.loss)
        rays = min(self.rays_per_frame, self.eval_rays_per_frame)
        if self.iterations < 1 or rays < 1 or not self.lr > 0:
            raise ConfigError("Stage C needs iterations, rays per frame and lr above zero")
        if not self.beta >= 0 or self.checkpoint_every < 1:
            raise ConfigError("beta must be >= 0 and checkpoint_every positive")


def _b(**fields) -> StageBConfig:
    """A preset's ``StageBConfig``: its observation losses ``DEFAULT_LOSS`` and its
    headroom ``DEFAULT_VISCOSITY_HEADROOM`` unless given."""
    return StageBConfig(**{"loss": DEFAULT_LOSS, "viscosity_headroom": DEFAULT_VISCOSITY_HEADROOM,
                           **fields})  # fmt: skip


def _c(**fields) -> StageCConfig:
    """A preset's ``StageCConfig``, as ``_b``."""
    return StageCConfig(**{"loss": DEFAULT_LOSS, **fields})


@dataclass(frozen=True)
class LearnPreset:
    """Sizes of Stages B and C, and how many video frames they observe."""

    stage_b: StageBConfig
    stage_c: StageCConfig
    frames: int | None
    """Observed frames (the paper: 50 of 60, the last 10 kept for future prediction)."""
    neurofluid: StageBConfig = _b(iterations=100, lr=1e-4, rays_per_frame=32)
    """The NeuroFluid baseline (all of T_θ through the renderer)."""
    sysid: StageBConfig = _b(iterations=100, lr=0.05, rays_per_frame=32)
    """The Sys-ID baseline (log ν and log ρ through the renderer)."""
    stage_c_particles: StageCConfig | None = None
    """Stage C when the fluid is learned from particles (``learn PARTICLES``; None: as
    from a video, ``stage_c``)."""


_TINY_EVAL_RAYS = 256
"""``tiny``'s fixed rays a frame for the reported errors: its frames have 768 pixels (3
views of 16²)."""

_FEW_FRAMES = {"gradients": "batched", "frames_per_step": 8, "refresh_every": 5}
"""The CPU presets' Stage B update: 8 drawn frames an iteration, each one batched step from
a rollout without gradients rerun every 5 iterations (Algorithm 1's update). Full
backpropagation through the issue-24 models' 50 steps (SPH viscosity, relaxation) takes
12.8 s an iteration at the demo's 30 frames beside another job, this 1.6-2.2 s at 50."""

# The paper's rate (1e-4) moves a per-particle latent by about 1e-4 an iteration, which
# needs its 100k iterations; the smaller presets take larger steps. From particles Stage C
# at `small` and `demo` takes 1e-2 (1e-3 from a video): at 1e-3 its 60 iterations left the
# prior learner short of Stage B's posterior (KL 1892 -> 231 nats a particle), so a fluid
# whose posterior read ν 0.388 ran at 0.16 in a new scene (129 mm off against 47 mm with
# the reading pinned); at 1e-2 the KL ends at 2.5 and the adapted prior applies 0.52 (58
# mm), within 1.8 mm of the pinned reading for the thinner fluids. From a video, whose
# Stage B reads thick fluids about 1.5 x too thick, carrying the reading made the transfer
# worse (the five Cuboid videos' own-ν errors 125 -> 143 mm on average, the two-fluid
# video's unseen scenes 54.3 -> 70.5 mm d-bar), so a video's Stage C keeps 1e-3. The whole
# budget, 60 x 1e-2, stays under the paper's 50k x 1e-4.
LEARN_PRESETS = {
    "tiny": LearnPreset(
        _b(
            iterations=12,
            lr=0.2,
            rays_per_frame=64,
            checkpoint_every=4,
            eval_rays_per_frame=_TINY_EVAL_RAYS,
        ),
        _c(
            iterations=6,
            lr=1e-2,
            rays_per_frame=64,
            checkpoint_every=3,
            eval_rays_per_frame=_TINY_EVAL_RAYS,
        ),
        frames=None,
        neurofluid=_b(
            iterations=6,
            lr=1e-3,
            rays_per_frame=64,
            checkpoint_every=3,
            eval_rays_per_frame=_TINY_EVAL_RAYS,
        ),
        sysid=_b(
            iterations=6,
            lr=0.2,
            rays_per_frame=64,
            checkpoint_every=3,
            eval_rays_per_frame=_TINY_EVAL_RAYS,
        ),
    ),
    "small": LearnPreset(
        _b(iterations=100, lr=2e-2, rays_per_frame=32, checkpoint_every=10, **_FEW_FRAMES),
        _c(iterations=60, lr=1e-3, rays_per_frame=32, checkpoint_every=10),
        frames=50,
        stage_c_particles=_c(iterations=60, lr=1e-2, rays_per_frame=32, checkpoint_every=10),
    ),
    "demo": LearnPreset(  # make demo: the small models on a 30-frame, 8-view video
        _b(iterations=60, lr=2e-2, rays_per_frame=32, checkpoint_every=10, **_FEW_FRAMES),
        _c(iterations=25, lr=1e-3, rays_per_frame=32, checkpoint_every=10),
        frames=30,
        stage_c_particles=_c(iterations=25, lr=1e-2, rays_per_frame=32, checkpoint_every=10),
    ),
    "paper": LearnPreset(
        _b(iterations=100_000, lr=1e-4, rays_per_frame=1024, checkpoint_every=1000),
        _c(iterations=50_000, lr=1e-4, rays_per_frame=1024, checkpoint_every=1000),
        frames=50,
        neurofluid=_b(iterations=100_000, lr=1e-4, rays_per_frame=1024, checkpoint_every=1000),
        sysid=_b(iterations=10_000, lr=1e-2, rays_per_frame=1024, checkpoint_every=1000),
    ),
}
