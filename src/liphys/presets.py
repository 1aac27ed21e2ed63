"""Named sizes for dataset generation: ``tiny`` (tests), ``small`` (a 2-core CPU),
``paper`` (the paper's sizes). Presets are data; the code path is the same."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from liphys.errors import ConfigError


@dataclass(frozen=True)
class GeneratePreset:
    particle_radius: float
    """Fluid particle radius, m (the paper: 0.025)."""
    n_train: int
    """Training scenes of the particle dataset (the paper: 540)."""
    n_test: int
    """Held-out test scenes (the paper: 60)."""
    n_frames: int
    """Frames per particle-dataset scene at 50 fps (the paper: 200 = 4 s)."""
    eval_frames: int
    """Frames per evaluation sequence (the paper: 60)."""
    eval_per_set: int
    """Sequences per property set in each evaluation set (the paper: 50)."""
    map_cells_per_metre: float
    """Volume-map resolution of the container walls."""
    fps: float = 50.0
    """Frames per second of the recorded data."""
    viscosity_range: tuple[float, float] = (0.01, 0.4)
    """Particle dataset: viscosity ~ U(lo, hi) (Appendix C.1)."""
    density_range: tuple[float, float] = (500.0, 2000.0)
    """Particle dataset: rest density ~ U(lo, hi), kg/m^3 (Appendix C.1)."""


PRESETS = {
    "tiny": GeneratePreset(
        0.08,
        n_train=3,
        n_test=1,
        n_frames=25,
        eval_frames=15,
        eval_per_set=1,
        map_cells_per_metre=5.0,
    ),
    "small": GeneratePreset(
        0.05,
        n_train=540,
        n_test=60,
        n_frames=200,
        eval_frames=60,
        eval_per_set=50,
        map_cells_per_metre=10.0,
    ),
    "paper": GeneratePreset(
        0.025,
        n_train=540,
        n_test=60,
        n_frames=200,
        eval_frames=60,
        eval_per_set=50,
        map_cells_per_metre=10.0,
    ),
}


def _resolve(registry: dict, name: str, overrides: dict):
    """``registry[name]`` with ``overrides`` applied; unknown names and fields fail loudly."""
    try:
        p = registry[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(registry)}") from None
    return overridden(p, overrides)


def overridden(p, overrides: dict | None):
    """The dataclass ``p`` with ``overrides`` applied (``None`` values are ignored);
    unknown fields fail loudly."""
    overrides = overrides or {}
    known = {f.name for f in fields(p)}
    bad = set(overrides) - known
    if bad:
        raise ConfigError(f"unknown preset fields {sorted(bad)}; known: {sorted(known)}")
    return replace(p, **{k: v for k, v in overrides.items() if v is not None})


def get_preset(name: str, **overrides) -> GeneratePreset:
    """A preset by name, with fields overridden (``None`` values are ignored)."""
    p = _resolve(PRESETS, name, overrides)
    if not p.particle_radius > 0:
        raise ConfigError(f"particle radius must be positive, got {p.particle_radius}")
    for k in ("n_train", "n_test", "eval_per_set"):
        if getattr(p, k) < 0:
            raise ConfigError(f"{k} must be >= 0, got {getattr(p, k)}")
    from liphys.scenes.scene import check_properties

    for (v, d), what in (
        ((p.viscosity_range[0], p.density_range[0]), "lower"),
        ((p.viscosity_range[1], p.density_range[1]), "upper"),
    ):
        try:
            check_properties(v, d)
        except ConfigError as e:
            raise ConfigError(f"the {what} end of a sampling range: {e}") from None
    if p.viscosity_range[0] > p.viscosity_range[1] or p.density_range[0] > p.density_range[1]:
        raise ConfigError("a sampling range must be given as LOW HIGH")
    for k in ("n_frames", "eval_frames"):
        if getattr(p, k) < 1:
            raise ConfigError(f"{k} must be >= 1, got {getattr(p, k)}")
    return p


@dataclass(frozen=True)
class SimulatorPreset:
    """Sizes of Stage A: the simulator's widths, its training and its evaluation."""

    channels: tuple[int, ...]
    """Transition network blocks (the paper, after Ummenhofer et al.: 32, 64, 64, 3)."""
    encoder_channels: tuple[int, ...]
    """Shared feature encoder blocks (3 in the paper)."""
    gru_hidden: int
    """Prior and posterior GRU width."""
    iterations: int
    """Training iterations (the paper: 50k)."""
    batch_size: int
    """Windows per iteration (the paper: 16)."""
    lr: float = 1e-3
    """Adam's initial learning rate (the paper: 1e-3)."""
    decay_start: float = 0.5
    """Fraction of the iterations after which the rate halves (the paper: 25k of 50k)..."""
    decay_every: float = 0.1
    """...and then every this fraction (the paper: 5k of 50k)."""
    checkpoint_every: int = 500
    """Iterations between checkpoints (the last one is always written)."""
    eval_scenes: int = 60
    """Test scenes evaluated (the paper: all 60)."""
    eval_samples: int = 10
    """Latent samples per scene for probabilistic models (the paper: 10)."""
    n_given: int = 10
    """Given frames of a long rollout (the paper: 10)..."""
    rollout_steps: int = 190
    """...and the frames predicted after them (the paper: 190)."""
    short_stride: int = 10
    """Start frames of the short-term (d_{t+1}, d_{t+2}) windows are this far apart."""
    # -- the training recipe (docs/studies/stage-a-recipe.md: what each lever does) --
    init: str = ""
    """Warm start of the transition network: ``dlf`` (DeepLagrangianFluids' published
    weights; needs widths 32, 64, 64, 3), a Sys-ID model (a shipped name such as
    ``small-sysid``, a run folder or a checkpoint: its transition, with its viscosity and
    density inputs as latent dimensions 0 and 1) or empty (``none`` on the command line:
    random initial weights)."""
    noise: float = 0.0
    """Std of Gaussian noise on the given frames' positions, m (velocities get this
    std divided by dt), so the model learns to correct its own drift (as GNS does)."""
    noise_walk: bool = False
    """Draw ``noise`` as a random walk over the given frames (GNS's scheme) instead of
    independently per frame: each frame adds a step of std ``noise / sqrt(k)`` to the
    previous frame's offset (k given frames), so the last frame is off by ``noise`` while
    each velocity (a step over dt) carries 1 / sqrt(2k) of the noise that independent
    draws of the same size put into a finite difference (2 frames: half). The target
    stays the true next frames, so the model learns to pull a jittered configuration
    back, with less noise in the velocities."""
    free_flight: float = 0.0
    """Share of training windows replaced by a free flight with its exact truth: the
    window's scene's first frame (a body at rest shape) moved away from every wall and
    thrown with a random velocity, so that its frames follow the parabola of gravity and
    its shape stays as it is (what DFSPH does to a body no wall reaches). The network
    learns to leave such a body alone (issue 24's free-flight shape); 0: none."""
    rotate: bool = False
    """Rotate every training window, container included, by a random angle about the
    vertical axis (as DeepLagrangianFluids does)."""
    position_grad: bool = True
    """Gradients through the neighbourhood geometry of predicted positions from one
    step to the next (DeepLagrangianFluids' Open3D layers have none)."""
    transition: str = "cconv"
    """``cconv`` (the paper's) or ``sph_viscosity`` (Sys-ID: SPlisHSPlasH's Standard
    viscosity term with each particle's ν before the network; ``SimulatorConfig``)."""
    conserve_momentum: bool = False
    """Project the correction so that a fluid body no wall reaches keeps its linear and
    angular momentum (``SimulatorConfig.conserve_momentum``)."""
    antisymmetric: bool = False
    """DMCF's antisymmetric, momentum-conserving last layer in the transition network
    (``SimulatorConfig.antisymmetric``)."""
    relax_iterations: int = 0
    """Density-relaxation iterations after the network's correction
    (``SimulatorConfig.relax_iterations``; 0: none)."""
    viscosity_substeps: int = 1
    """Backward-Euler steps of dt / K a frame for the ``sph_viscosity`` transition's
    viscosity term (``SimulatorConfig.viscosity_substeps``; 1: one step of dt)."""
    integrator: str = "dlf"
    """The transition's step before the correction (``SimulatorConfig.integrator``):
    ``dlf`` (DeepLagrangianFluids', a free body falls half of g dt^2 a step short) or
    ``ballistic`` (exact in free fall, velocities defined the same way everywhere)."""
    velocity_input: str = "absolute"
    """What the transition network reads of the velocities (``SimulatorConfig.velocity_input``):
    ``absolute`` (DeepLagrangianFluids') or ``relative`` (to the neighbourhood's mean,
    with that mean itself only where walls are near)."""
    window: tuple[int, int] = (2, 2)
    """Given and predicted frames per training window (the paper: 2 and 2)."""
    latent_std: float = 0.0
    """Initial std of the prior's and the posterior's latents: their heads' std outputs
    start at this constant and their mean outputs at zero, so the latent begins as a
    narrow constant and carries only what the loss asks for (0: the heads' default
    initialisation, std about 0.69 and means of random features)."""
    max_start: int = 0
    """Training windows start before this frame (0: anywhere). The first frames of a
    scene are where the fluid falls, splashes and spreads, so where its viscosity shows;
    later it mostly lies still, whatever its viscosity."""
    late_share: float = 0.0
    """With ``max_start``: the share of training windows drawn from anywhere in the scene
    instead (the same draw, ``scene_draw``, over every window), so the model also learns
    the settled fluid that Table 2's one-step error is mostly measured on (0: every
    window starts before ``max_start``)."""
    latent_lr: float = 0.0
    """Adam's initial rate for the latent chains (encoder, prior and posterior), halved
    on the same schedule as ``lr`` (0: ``lr`` for every weight)."""
    freeze_transition: int = 0
    """Iterations at the start during which the transition's weights are not updated
    (after a Sys-ID warm start: the posterior and prior first learn to give the latent
    dimensions the transition already reads; 0: train everything from the start)."""
    pushforward: int = 0
    """Frames each training window is first rolled out without gradients before its
    predicted frames are compared with the truth, so the network learns from its own
    drifted states (GNS's pushforward trick, DMCF's warm-up; a latent model draws those
    frames' latents from its posterior as in the compared ones, and their KL terms count;
    0: from the true given frames, as the paper)."""
    pushforward_draw: str = "fixed"
    """How many of the ``pushforward`` frames a window rolls out first: ``fixed`` (all
    of them, every iteration) or ``uniform`` (a number drawn each iteration from 0 to
    ``pushforward``, so some windows still start from the true given frames and the
    one-step error d_t+1 keeps its own signal; GNS draws its noise likewise)."""
    scene_draw: str = "uniform"
    """How training windows are drawn: ``uniform`` (every window alike, as the paper) or
    ``log_viscosity`` (a window's weight is its scene's mean 1/nu, which makes the drawn
    viscosities log-uniform on a dataset drawn uniformly in nu: the paper's U(0.01, 0.4)
    holds 6 of its 540 ``small`` scenes below nu 0.015 and 152 above 0.3)."""
    compare_schedule: tuple[int, ...] = ()
    """A curriculum of compared frames: the run is cut into as many equal parts as
    numbers given, and part k compares the k-th number of predicted frames (after the
    pushforward), e.g. 2 5 10 with ``--window 2 10`` (each at most the window's
    predicted frames; empty: all of them, every iteration)."""


SIMULATOR_PRESETS = {
    "tiny": SimulatorPreset(
        (8, 16, 16, 3),
        (8, 16, 16),
        16,
        iterations=20,
        batch_size=2,
        checkpoint_every=10,
        eval_scenes=1,
        eval_samples=2,
        n_given=3,
        rollout_steps=10,
        short_stride=5,
    ),
    "small": SimulatorPreset(
        (32, 64, 64, 3),
        (16, 32, 32),
        32,
        iterations=2500,
        batch_size=4,
        lr=5e-4,
        checkpoint_every=250,
        eval_scenes=12,
        window=(2, 3),
        init="dlf",
        noise=0.0005,
        rotate=True,
    ),
    "paper": SimulatorPreset((32, 64, 64, 3), (32, 64, 64), 64, iterations=50_000, batch_size=16),
}


def get_simulator_preset(name: str, **overrides) -> SimulatorPreset:
    """A Stage A preset by name, with fields overridden (``None`` values are ignored)."""
    p = _resolve(SIMULATOR_PRESETS, name, overrides)
    for k in ("iterations", "batch_size", "checkpoint_every", "eval_scenes", "eval_samples"):
        if getattr(p, k) < 1:
            raise ConfigError(f"{k} must be >= 1, got {getattr(p, k)}")
    if not p.lr > 0:
        raise ConfigError(f"the learning rate must be positive, got {p.lr}")
    if not (p.latent_std == 0 or 1e-3 < p.latent_std < 10):
        raise ConfigError(
            f"--latent-std must be 0 (default initialisation) or between 0.001 and 10, got "
            f"{p.latent_std}"
        )
    if p.max_start < 0:
        raise ConfigError(f"--max-start must be >= 0 (0: windows anywhere), got {p.max_start}")
    if not 0.0 <= p.late_share <= 1.0:
        raise ConfigError(f"--late-share {p.late_share:g}: give the share of windows, from 0 to 1")
    if p.late_share and not p.max_start:
        raise ConfigError(
            "--late-share draws a share of the windows past --max-start; without --max-start "
            "every window is drawn from anywhere already (give --max-start F, or drop it)"
        )
    if p.latent_lr < 0:
        raise ConfigError(f"--latent-lr must be positive (or 0: --lr), got {p.latent_lr}")
    if p.freeze_transition < 0:
        raise ConfigError(f"--freeze-transition must be >= 0, got {p.freeze_transition}")
    return p


@dataclass(frozen=True)
class VisualPreset:
    """Sizes of the visual side: ground-truth videos, PhysNeRF and initial-state estimation."""

    width: int
    """Image width and height, pixels (the paper: 400 x 400)."""
    height: int
    n_views: int
    """Cameras on the upper hemisphere (the paper: 20)."""
    n_frames: int
    """Frames of a video (the paper: 60, 50 for inference and 10 for validation)."""
    spp: int
    """Mitsuba samples per pixel of the ground-truth images."""
    fov_deg: float = 40.0
    """Horizontal field of view of the cameras."""
    # PhysNeRF
    nerf_width: int = 256
    """Hidden width of PhysNeRF's MLPs (NeRF: 256)."""
    nerf_depth: int = 8
    """Hidden layers of the density trunk (NeRF: 8, with a skip at the middle)."""
    n_coarse: int = 64
    """Coarse samples per ray (the paper: 64)..."""
    n_fine: int = 128
    """...and fine samples (the paper: 128)."""
    n_neighbours: int = 20
    """Particles of a sample point's encoding (the paper: 20; x1.3 for the coarse network)."""
    radius_scale: float = 3.0
    """Encoding radius in particle radii (the paper: 3; x1.3 for the coarse network)."""
    coarse_scale: float = 1.3
    renderer_iterations: int = 100_000
    """Renderer pretraining iterations."""
    finetune_iterations: int = 100_000
    """Fine-tuning iterations on a new video's first frame (the paper: 100k)."""
    rays_per_batch: int = 1024
    renderer_lr: float = 5e-4
    """Adam's rate for pretraining PhysNeRF (decays to a tenth over the run)..."""
    finetune_lr: float = 3e-4
    """...and for fine-tuning on a new video's first frame (the paper: 3e-4)."""
    renderer_checkpoint_every: int = 5000
    # initial state
    grid_cells: int = 128
    """Voxel cells along the longest side of the scene bounds (initial state)."""
    grid_iterations: int = 3000
    """Optimisation steps of the voxel radiance field."""
    grid_rays: int = 4096
    """Rays per step of the voxel radiance field."""
    grid_threshold: float = 0.05
    """A voxel of the fitted field is fluid where a voxel-long step through it is at
    least this opaque. Calibrated on the ``small`` renderer's three training videos,
    whose true particles are known (docs/RESULTS.md): 0.5 left 17-29 % of their volume
    out; 0.05 leaves 4-7 % out, with the best volume overlap."""


_SMALL_VISUAL = VisualPreset(
    96,
    96,
    n_views=10,
    n_frames=60,
    spp=16,
    nerf_width=128,
    nerf_depth=4,
    n_coarse=32,
    n_fine=64,
    renderer_iterations=2000,
    finetune_iterations=500,
    rays_per_batch=512,
    renderer_lr=1e-3,
    finetune_lr=1e-3,
    renderer_checkpoint_every=250,
    grid_cells=64,
    grid_iterations=600,
    grid_rays=2048,
)
"""The ``small`` visual preset, which ``demo`` shrinks."""

VISUAL_PRESETS = {
    "tiny": VisualPreset(
        16,
        16,
        n_views=3,
        n_frames=3,
        spp=4,
        nerf_width=32,
        nerf_depth=2,
        n_coarse=16,
        n_fine=16,
        renderer_iterations=60,
        finetune_iterations=10,
        rays_per_batch=256,
        renderer_lr=2e-3,
        finetune_lr=2e-3,
        renderer_checkpoint_every=30,
        grid_cells=24,
        grid_iterations=150,
        grid_rays=512,
    ),
    "small": _SMALL_VISUAL,
    # make demo: fewer, smaller images of 30 frames, a shorter fine-tune
    "demo": replace(
        _SMALL_VISUAL,
        width=64,
        height=64,
        n_views=8,
        n_frames=30,
        spp=8,
        finetune_iterations=150,
        renderer_checkpoint_every=50,
        grid_cells=48,
        grid_iterations=300,
    ),
    "paper": VisualPreset(400, 400, n_views=20, n_frames=60, spp=64),
}


def get_visual_preset(name: str, **overrides) -> VisualPreset:
    """A visual preset by name, with fields overridden (``None`` values are ignored)."""
    p = _resolve(VISUAL_PRESETS, name, overrides)
    for k in ("width", "height", "n_views", "n_frames", "spp", "n_coarse", "n_neighbours"):
        if getattr(p, k) < 1:
            raise ConfigError(f"{k} must be >= 1, got {getattr(p, k)}")
    if p.n_fine < 0:
        raise ConfigError(f"n_fine must be >= 0, got {p.n_fine}")
    if not 0 <= p.grid_threshold < 1:
        raise ConfigError(f"grid_threshold is an opacity in [0, 1), got {p.grid_threshold}")
    return p
