"""``liphys learn``: from a multi-view video of an unknown fluid to a simulator of it.

Algorithm 1 end to end, one resumable stage after another, each in its own folder of
``FLUID/``:

1. ``initial/``: the first frame's particles, estimated from the images;
2. ``renderer/``: the renderer fine-tuned on the first frame and those particles;
3. ``stage_b/``: the visual posterior ``q(ẑ)`` through the frozen simulator and renderer;
4. ``stage_c/``: the prior learner adapted to it;
5. ``simulator.pt`` (the adapted simulator, a Stage A checkpoint that every command
   taking a simulator reads, ``liphys simulate FLUID`` among them) and ``fluid.json``
   (what was learned, each stage's figures, where everything came from).

Each stage is skipped when its result is already there, and resumes from its newest
checkpoint when it was interrupted, so running the same command again after a kill
goes on where it stopped. Another command on the same folder is refused.
``stop_after`` (``--stop-after initial|renderer``) ends the call after the first or the
second stage, so those can be prepared before the simulator exists or shared: the same
command without it goes on from there, and ``--reuse`` takes them into other folders.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from liphys.data.files import write_json_atomic
from liphys.data.video import VideoFolder, image_border
from liphys.errors import ConfigError, DatasetError
from liphys.presets import overridden
from liphys.stages.configs import (  # noqa: F401 - re-exported
    DEFAULT_SAMPLING,
    LEARN_PRESETS,
    METHODS,
    PROPERTY_FITS,
    SAMPLINGS,
    STOP_AFTER,
    LearnPreset,
    StageBConfig,
    StageCConfig,
)

FLUID_FORMAT = "liphys.fluid"


def learn_preset(name: str) -> LearnPreset:
    try:
        return LEARN_PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose {', '.join(LEARN_PRESETS)}") from None


def _request(video, simulator, renderer, preset, container, b, c, frames) -> dict:
    return {
        "video": str(Path(video).resolve()),
        "simulator": str(simulator),
        "renderer": None if renderer is None else str(renderer),
        "preset": preset,
        "container": container,
        "frames": frames,
        "stage_b": asdict(b),
        "stage_c": asdict(c),
    }


OLD_DEFAULTS = (
    ("sampling", "--sampling random", "sampling"),
    ("stage_b.loss", "--loss photometric", "sampling"),
    ("stage_b.gradients", "--gradients full", "sampling"),
    ("stage_b.frames_per_step", "--b-frames-per-step 0", "sampling"),
    ("stage_b.refresh_every", "--b-refresh-every 1", "sampling"),
    ("stage_b.viscosity_headroom", "--b-viscosity-headroom 1", "stage_b.viscosity_headroom"),
    ("horizon", "--sysid-horizon 0", "horizon"),
)
"""The request keys whose defaults changed (on 2026-12-22, the headroom on 2026-12-24,
the Sys-ID fit's multiple shooting on 2026-12-25), the flags that ask for the old ones,
and the key whose absence from a folder's request marks it as made before the change
(its refusal names those flags)."""


def _holds(saved: dict, dotted: str) -> bool:
    """Whether a saved request has the key ``a.b``."""
    head, _, rest = dotted.partition(".")
    return head in saved and (not rest or _holds(saved[head], rest))


def _claim(out: Path, request: dict) -> None:
    """Write ``request.json``, or refuse a folder that holds another learning run."""
    from liphys.store.checkpoint import config_differences, field_defaults

    path = out / "request.json"
    if path.is_file():
        saved = json.loads(path.read_text())
        # a folder from before multiple shooting has no horizon: its fit was one rollout
        new = {"stage_b": field_defaults(StageBConfig), "stage_c": field_defaults(StageCConfig),
               "horizon": 0}  # fmt: skip
        diff = config_differences(saved, request, defaults=new)
        if diff:
            hint = ""
            old = [flags for key, flags, mark in OLD_DEFAULTS
                   if any(d.startswith(key) for d in diff) and not _holds(saved, mark)]  # fmt: skip
            if old:
                hint = f" (a folder made before the defaults changed resumes with {' '.join(old)})"
            raise ConfigError(
                f"{out} holds another learning run ({'; '.join(diff[:4])}); use another "
                f"--out, or the same arguments to resume it{hint}"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, request)


def _bare(video: Path) -> bool:
    """A NeRF / D-NeRF folder: ``transforms.json`` and images, no ``scene.json``."""
    return not (video / "scene.json").is_file() and (video / "transforms.json").is_file()


def prepared_video(video, out: Path, sim, container: str) -> Path:
    """The video folder the stages read for a bare one (``_bare``): ``FLUID/video/``, links
    to its files and a ``scene.json`` derived from what the user gave, the particle
    radius from the simulator, the bounds and walls from ``--container``, the frame rate
    from the simulator's step (or ``transforms.json``'s ``fps``), a white background, or,
    where the images have no alpha, the median colour of the first frame's image borders
    (what ``VideoFolder.masks`` keys the fluid's mask on)."""
    import os

    from liphys.scenes import make_container

    video = Path(video)
    c = make_container(container)
    tf = json.loads((video / "transforms.json").read_text())
    fps = tf.get("fps", 1.0 / sim.config.dt) if isinstance(tf, dict) else 1.0 / sim.config.dt
    dst = out / "video"
    dst.mkdir(parents=True, exist_ok=True)
    for entry in video.iterdir():
        link = dst / entry.name
        if entry.name != "scene.json" and not link.exists():
            os.symlink(entry.resolve(), link)
    scene = {
        "particle_radius": sim.config.particle_radius,
        "container": container,
        "bounds": [list(map(float, c.lo)), list(map(float, c.hi))],
        "fps": float(fps),
        "background": [1.0, 1.0, 1.0],
        "derived_by": "liphys learn: the video came without scene.json",
    }
    write_json_atomic(dst / "scene.json", scene)
    rgba = VideoFolder(dst).images(0)
    if not np.any(rgba[..., 3] < 1.0 - 1e-6):  # no alpha: the plain colour behind the fluid
        rim = image_border(rgba[..., :3]).reshape(-1, 3)
        scene["background"] = [round(float(x), 4) for x in np.median(rim, axis=0)]
        scene["background_from"] = "the median colour of frame 0's image borders (no alpha)"
        write_json_atomic(dst / "scene.json", scene)
    return dst


def _video(video, container: str | None, sim) -> VideoFolder:
    v = VideoFolder(video)
    if container is not None:
        from liphys.scenes import make_container

        make_container(container)  # a clear error for an unknown name
        v.scene["container"] = container
    elif not v.scene.get("container"):
        raise ConfigError(f"{v.path}: the video names no container (scene.json); pass --container")
    return v


PREPARED = "prepared.json"
"""What a ``learn --stop-after`` call leaves in place of ``fluid.json``: the request, the
observed frames and the first two stages' figures (``fluid_inputs`` reads it)."""

_CHECK = {"ours": "B", "no_stage_b": "C", "neurofluid": "neurofluid", "sysid": "sysid",
          "pacnerf": "pacnerf"}  # fmt: skip


def _method_simulator(sim, method: str):
    """The simulator a method fits through: PAC-NeRF's MPM at ``sim``'s sizes, else ``sim``."""
    if method != "pacnerf":
        return sim
    from liphys.models import build_simulator
    from liphys.models.mpm import pacnerf_config

    return build_simulator(pacnerf_config(sim.config))


def learn(
    video,
    simulator,
    renderer,
    out,
    preset: str = "small",
    container: str | None = None,
    frames: int | None = None,
    gradients: str | None = None,
    recompute: bool | None = None,
    seed: int = 0,
    progress: bool = True,
    method: str = "ours",
    reuse=None,
    initial=None,
    stop_after: str | None = None,
    loss: str | None = None,
    stage_b: dict | None = None,
    stage_c: dict | None = None,
    fit_velocity: bool | None = None,
    sysid_fit: str = "search",
    bodies: int | None = None,
    sampling: str | None = None,
) -> dict:
    """Run (or resume) every stage; returns ``fluid.json``'s content. ``loss``: the
    observation losses' weights of Stages B, C and the baselines (``stage_b.parse_loss``;
    None: the photometric loss alone). ``stage_b``, ``stage_c``: fields of the preset's
    ``StageBConfig`` and ``StageCConfig`` to override (``learn --b-iterations 1000``).
    ``fit_velocity``: Stage B and the baselines also fit the first frame's velocity.
    ``sysid_fit``: how ``--method sysid`` fits ν (``baselines.SYSID_FITS``).
    ``reuse``: another fluid folder of the same video whose first frame and warmed-up
    renderer are taken as they are (a baseline then fits through exactly the renderer ours did).
    ``initial``: a particle file whose first frame replaces the estimate (Table 6's
    Ours†, the true initial state). ``stop_after``: ``initial`` or ``renderer`` ends
    the call after that stage, with what it made (``{"stopped_after": ...}``) and no
    ``fluid.json``. ``bodies``: fluid bodies in the video (default: its ``scene.json``'s
    ``bodies``, else 1); with more than one, Stage C adapts one prior learner to each
    (``initial_state.split_bodies`` assigns the first frame's particles). ``sampling``:
    how the estimated first frame's particles fill its occupancy
    (``configs.SAMPLINGS``; None: ``DEFAULT_SAMPLING``, a lattice)."""
    from liphys.stages.stage_a import load_simulator
    from liphys.stages.stage_b import check_latent_search, check_simulator, observed_frames

    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    from liphys.stages.baselines import SYSID_FITS

    if sysid_fit not in SYSID_FITS:
        raise ConfigError(f"--sysid-fit {sysid_fit!r}: choose one of {', '.join(SYSID_FITS)}")
    if stop_after is not None and stop_after not in STOP_AFTER:
        raise ConfigError(f"--stop-after {stop_after!r}: choose one of {', '.join(STOP_AFTER)}")
    if stop_after is not None and reuse is not None:
        raise ConfigError(
            "--reuse takes the first frame and the renderer from another folder, so there "
            "is nothing to stop after; drop --stop-after or --reuse"
        )
    out = Path(out)
    lp = learn_preset(preset)
    b_cfg = replace(lp.stage_b, seed=seed)
    if gradients is not None:
        b_cfg = replace(b_cfg, gradients=gradients)
    if recompute is not None:
        b_cfg = replace(b_cfg, recompute=recompute)
    c_cfg = replace(lp.stage_c, seed=seed)
    b_cfg, c_cfg = overridden(b_cfg, stage_b), overridden(c_cfg, stage_c)
    shared = {}  # what Stage B's config and the baselines' share
    from liphys.stages.stage_b import parse_loss

    weights = parse_loss(loss if loss is not None else b_cfg.loss)  # the preset's by default
    if loss is not None:
        # the photometric loss alone is written "", as folders from before --loss hold it
        alone = weights == {"photometric": 1.0}
        shared["loss"] = "" if alone else ",".join(f"{k}={w:g}" for k, w in weights.items())
        c_cfg = replace(c_cfg, loss=shared["loss"])
    needs_renderer = "photometric" in weights
    if renderer is None and needs_renderer and reuse is None:
        raise ConfigError(
            "learning from a video through the photometric loss needs --renderer (a renderer "
            "run folder); or learn with --loss silhouette or --loss geometry, which need none"
        )
    if renderer is None and stop_after == "renderer":
        raise ConfigError("--stop-after renderer: no --renderer was given to warm up")
    if fit_velocity:  # Stage C starts from Stage B's fitted velocity
        shared["fit_velocity"] = True
    b_cfg = replace(b_cfg, **shared)
    lp = replace(lp, sysid=replace(lp.sysid, **shared),
                 neurofluid=replace(lp.neurofluid, **shared))  # fmt: skip
    sim, sim_meta = load_simulator(simulator)
    sim = _method_simulator(sim, method)
    check_simulator(sim, None, _CHECK[method])  # the right kind of model, before any work
    if method == "ours":
        check_latent_search(sim, b_cfg)
    given = Path(video)
    if _bare(given) and container is None:
        raise ConfigError(
            f"{given} has no scene.json, so it names no container; pass --container "
            "(box or pillar) so the fluid's walls and the scene's bounds are known"
        )
    request = _request(video, simulator, renderer, preset, container, b_cfg, c_cfg, frames)
    if reuse is not None and initial is not None:
        raise ConfigError("--reuse takes the other fluid's first frame; do not give --initial")
    if sampling is not None and sampling not in SAMPLINGS:
        raise ConfigError(f"--sampling {sampling!r}: choose one of {', '.join(SAMPLINGS)}")
    if sampling is not None and (reuse is not None or initial is not None):
        flag = "--reuse" if reuse is not None else "--initial"
        raise ConfigError(
            f"--sampling shapes the estimated first frame, and {flag} gives one instead; "
            "drop one of them"
        )
    sampling = sampling or DEFAULT_SAMPLING
    if reuse is None and initial is None and sampling != "random":
        request["sampling"] = sampling  # absent for random: older folders still resume
    request.update(method=method, reuse=None if reuse is None else str(Path(reuse).resolve()))
    if method in PROPERTY_FITS:
        request["sysid_fit"] = sysid_fit
    if initial is not None:
        request["initial"] = str(Path(initial).resolve())
    k = _body_count(bodies, given, method)
    if k > 1:
        request["bodies"] = k
    if _bare(given):  # the derived view is written into FLUID: claim it first
        _claim(out, request)
        video = prepared_video(given, out, sim, container)
    v = _video(video, container, sim)
    check_simulator(sim, v, _CHECK[method])  # radius and frame rate
    obs = observed_frames(v, frames if frames is not None else _default_frames(lp, v))
    if reuse is not None:
        _check_reuse(Path(reuse), given, needs_renderer)
    _claim(out, request)
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    src = Path(reuse) if reuse is not None else out
    if reuse is None:
        x0, warm, rend = _first_frame_and_renderer(v, video, given, renderer, out, preset, seed,
                                                   progress, initial, stop_after,
                                                   sampling)  # fmt: skip
        if stop_after is not None:
            prepared = {
                "stopped_after": stop_after,
                **_header(request, sim, x0, obs, out, warm, renderer),
                "seconds_this_call": round(time.perf_counter() - t0, 2),
            }
            write_json_atomic(out / PREPARED, prepared)
            return prepared
    else:
        from liphys.stages.renderer import load_renderer, read_particles

        x0 = read_particles(src / "initial" / "initial.h5")[0]
        warm, rend = None, None
        if (src / "renderer" / "metrics.json").is_file():
            warm = json.loads((src / "renderer" / "metrics.json").read_text())
            rend = load_renderer(src / "renderer")
    times["initial_and_renderer"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    labels = None
    if k > 1:
        from liphys.stages.initial_state import split_bodies

        labels = split_bodies(x0, k, v.radius)
    if method == "ours":
        learned, result = _ours(sim, simulator, rend, v, x0, b_cfg, c_cfg, obs, out, progress,
                                labels)  # fmt: skip
    elif method == "no_stage_b":
        learned, result = _no_stage_b(sim, rend, v, x0, c_cfg, obs, out, progress, labels)
    else:
        learned, result = _baseline(method, sim, rend, v, x0, lp, seed, obs, out, progress,
                                    sysid_fit)  # fmt: skip
    times[method] = time.perf_counter() - t0

    write_adapted(out / "simulator.pt", learned, simulator, sim_meta)
    fluid = {
        **_header(request, sim, x0, obs, src, warm, renderer),
        **result,
        "seconds_this_call": {k: round(t, 2) for k, t in times.items()},
    }
    write_json_atomic(out / "fluid.json", fluid)
    (out / PREPARED).unlink(missing_ok=True)  # superseded by fluid.json
    return fluid


def _header(request, sim, x0, obs, src: Path, warm: dict | None, renderer) -> dict:
    """What ``fluid.json`` and ``prepared.json`` both begin with."""
    head = {
        "format": FLUID_FORMAT,
        "request": request,
        "particle_radius": sim.config.particle_radius,
        "n_particles": int(len(x0)),
        "observed_frames": [obs[0], obs[-1]],
        "initial": json.loads((src / "initial" / "estimate.json").read_text()),
    }
    if warm is not None:
        keep = {k: warm[k] for k in ("psnr", "psnr_start") if k in warm}
        head["renderer"] = {**keep, "source": str(renderer)}
    return head


def fluid_inputs(fluid) -> tuple[dict, Path, object, object]:
    """What a finished fluid folder was learned from (or, after ``learn --stop-after
    renderer``, will be): ``fluid.json``'s (``prepared.json``'s) content, the
    video it observed (its derived ``video/`` for a folder without ``scene.json``), the
    first frame's particles and the warmed-up renderer (both from ``--reuse``'s folder
    when it took them from there)."""
    from liphys.stages.renderer import load_renderer, read_particles

    fluid = Path(fluid)
    path = fluid / "fluid.json"
    if not path.is_file() and (fluid / PREPARED).is_file():
        path = fluid / PREPARED  # learn --stop-after: the first frame and the renderer
    if not path.is_file():
        raise DatasetError(
            f"{fluid}: not a fluid folder (no fluid.json); make one with liphys learn, or "
            "liphys learn --stop-after renderer for the first frame and the renderer alone"
        )
    info = json.loads(path.read_text())
    if info.get("stopped_after") == "initial":
        raise DatasetError(
            f"{fluid}: learn stopped after the first frame, before the renderer; run the same "
            "command with --stop-after renderer (or without --stop-after)"
        )
    req = info.get("request", info)
    video = fluid / "video" if (fluid / "video" / "scene.json").is_file() else Path(req["video"])
    src = Path(req["reuse"]) if req.get("reuse") else fluid
    x0 = read_particles(src / "initial" / "initial.h5")[0]
    return info, video, x0, load_renderer(src / "renderer")


def reused_renderer(reuse) -> str | None:
    """The renderer a ``--reuse`` folder's warm-up started from (its request), so a
    command that reuses it need not name it again; None when the folder has no request."""
    try:
        return json.loads((Path(reuse) / "request.json").read_text()).get("renderer")
    except (OSError, ValueError):
        return None


def _check_reuse(reuse: Path, video: Path, needs_renderer: bool = True) -> None:
    path = reuse / "request.json"
    if not path.is_file() or not (reuse / "initial" / "estimate.json").is_file():
        raise ConfigError(
            f"--reuse {reuse}: not a fluid folder whose first frame is done; run liphys "
            "learn there first"
        )
    if needs_renderer and not (reuse / "renderer" / "metrics.json").is_file():
        raise ConfigError(
            f"--reuse {reuse}: its renderer is not warmed up (it was learned without one, or "
            "stopped before it), and the photometric loss needs one; learn this video "
            "with --renderer itself, or with --loss silhouette or --loss geometry"
        )
    theirs = json.loads(path.read_text())["video"]
    if theirs != str(video.resolve()) and not _same_first_frame(Path(theirs), video):
        raise ConfigError(
            f"--reuse {reuse} learned from {theirs}, not from {video.resolve()}, and the two "
            "videos' first frames differ; learn this video's first frame itself"
        )


def _same_first_frame(a: Path, b: Path) -> bool:
    """Whether two video folders show the same first frame: the same cameras and, image by
    image, the same pixels (another fluid dropped from the same start, say)."""
    try:
        va, vb = VideoFolder(a), VideoFolder(b)
    except Exception:  # noqa: BLE001 - not a readable video: not the same first frame
        return False
    fa, fb = va.frames[0], vb.frames[0]
    if len(fa) != len(fb) or va.radius != vb.radius:
        return False
    if any(not np.allclose(x.c2w, y.c2w) or x.intr != y.intr for x, y in zip(fa, fb, strict=True)):
        return False
    return bool(np.array_equal(va.images(0), vb.images(0)))


def _first_frame_and_renderer(v, video, given, renderer, out, preset, seed, progress,
                              initial=None, stop_after=None,
                              sampling=DEFAULT_SAMPLING):  # fmt: skip
    """Stages 1 and 2: the estimated (or given) first frame and the renderer warmed up on
    it (``stop_after="initial"``: the first frame only; ``warm`` and ``rend`` are None)."""
    from liphys.presets import get_visual_preset
    from liphys.render.video import truth_path
    from liphys.stages.initial_state import estimate_initial, write_estimate
    from liphys.stages.renderer import (
        load_renderer,
        make_renderer_config,
        read_particles,
        train_renderer,
    )

    init_dir = out / "initial"
    vp = get_visual_preset(preset)
    if not (init_dir / "estimate.json").is_file() and initial is not None:
        from liphys.stages.initial_state import write_initial

        x = read_particles(initial)[0]
        write_initial(x, v, init_dir, v.radius, 0, str(initial))
        report = {"estimate": {"given": str(initial), "n_particles": len(x)}}
        write_json_atomic(init_dir / "estimate.json", report)
    elif not (init_dir / "estimate.json").is_file():
        est = estimate_initial(v, vp, frame=0, sampling=sampling, seed=seed, progress=progress)
        truth = truth_path(given) if truth_path(given).is_file() else None
        write_estimate(est, v, init_dir, truth=truth)
    x0 = read_particles(init_dir / "initial.h5")[0]
    if stop_after == "initial" or renderer is None:  # renderer-free losses need no warm-up
        return x0, None, None
    r_cfg = make_renderer_config(
        [video], vp, preset, particles=[init_dir / "initial.h5"], frames=[0], init=renderer,
        seed=seed, device="cpu",
    )  # fmt: skip
    warm = train_renderer(
        out / "renderer", r_cfg, vp.rays_per_batch, vp.renderer_checkpoint_every, progress
    )
    return x0, warm, load_renderer(out / "renderer")


def _body_count(bodies, video: Path, method: str) -> int:
    """The fluid bodies to learn: ``--bodies``, else the video's ``scene.json``'s
    ``bodies``, else 1. Methods with no per-body part (one transition, or one fitted
    viscosity) learn the scene as one fluid; asking them for more by ``--bodies`` is
    refused."""
    path = Path(video) / "scene.json"
    said = json.loads(path.read_text()).get("bodies") if path.is_file() else None
    if said is not None and not (isinstance(said, int) and not isinstance(said, bool)
                                 and said >= 1):  # fmt: skip
        raise ConfigError(
            f'{path}: "bodies" must be a count of fluid bodies >= 1, got {said!r}; fix it, '
            "or pass --bodies"
        )
    k = bodies if bodies is not None else (said or 1)
    if not (isinstance(k, int) and k >= 1):
        raise ConfigError(f"--bodies must be a count of fluid bodies >= 1, got {k!r}")
    if k > 1 and method not in ("ours", "no_stage_b"):
        if bodies is None:
            return 1  # scene.json's count: this method learns the scene as one fluid
        raise ConfigError(
            f"--method {method} learns one fluid for the whole video; --bodies {k} needs "
            "a prior learner per body (--method ours or no_stage_b)"
        )
    return k


def _ours(sim, simulator, rend, v, x0, b_cfg, c_cfg, obs, out, progress, labels=None):
    """Stage B, then Stage C from the Stage A prior learner each time it starts afresh
    (with ``labels``, each particle's body: one copy of the prior learner a body)."""
    from liphys.stages.stage_a import load_simulator
    from liphys.stages.stage_b import StageB, load_posterior
    from liphys.stages.stage_c import StageC

    b_metrics = StageB(headroom(sim, b_cfg), rend, v, x0, b_cfg, obs, run=out / "stage_b",
                       bodies=labels).fit(progress)  # fmt: skip
    sim_c = headroom(load_simulator(simulator)[0], b_cfg)
    target = load_posterior(out / "stage_b")
    v0 = b_metrics.get("body_velocity")
    sc = StageC(sim_c, rend, v, x0, target, c_cfg, obs, run=out / "stage_c", v0=v0,
                bodies=labels)  # fmt: skip
    result = {"stage_b": b_metrics, "stage_c": sc.fit(progress)}
    if labels is not None:
        result["bodies"] = _body_report(sc, labels, target)
    return sim_c, result


def headroom(sim, b_cfg):
    """``sim`` applying ν up to ``b_cfg.viscosity_headroom`` times its range's top
    (``StageBConfig.viscosity_headroom``), where its latent reads viscosity."""
    if getattr(sim, "reads_viscosity", False) and b_cfg.viscosity_headroom != 1.0:
        top = b_cfg.viscosity_headroom * sim.config.viscosity_range[1]
        sim.with_viscosity_max(float(f"{top:.12g}"))  # 3 x 0.4 is 1.2, not 1.2000000000000002
    return sim


def _no_stage_b(sim, rend, v, x0, c_cfg, obs, out, progress, labels=None):
    """Stage C without a visual posterior: β = 0 (the KL to N(0, I) is only logged)."""
    from liphys.stages.stage_c import StageC

    zeros = torch.zeros(len(x0), sim.config.latent_dim)
    target = (zeros, torch.ones_like(zeros))
    sc = StageC(sim, rend, v, x0, target, replace(c_cfg, beta=0.0), obs, run=out / "stage_c",
                bodies=labels)  # fmt: skip
    result = {"stage_c": sc.fit(progress)}
    if labels is not None:
        result["bodies"] = _body_report(sc, labels)
    return sc.sim, result


def _body_report(sc, labels, target=None) -> dict:
    """``fluid.json``'s ``bodies``: each body's particles and, for a model that reads
    viscosity from its latents, the ν its adapted prior learner reads (the mean over the
    body's particles and the observed frames, on the prior's means) and its Stage B
    posterior's."""
    sim = sc.sim
    reads = getattr(sim, "reads_viscosity", False)
    lab = torch.as_tensor(np.asarray(labels))
    with torch.no_grad():
        _, priors = sc.rollout(sample=False)
        mu = torch.stack([m for m, _ in priors])  # [T, N, D]
        per = []
        for j in range(int(lab.max()) + 1):
            row: dict = {"body": j, "particles": int((lab == j).sum())}
            if reads:
                read = sim.transition.viscosity
                row["viscosity_read_prior"] = float(read(mu[:, lab == j].flatten(0, 1)).mean())
                if target is not None:
                    post = torch.as_tensor(target[0])[lab == j]
                    row["viscosity_read_stage_b"] = float(read(post).mean())
            per.append(row)
    return {"count": len(per), "order": "by the first frame's centre height, highest first",
            "per_body": per}  # fmt: skip


def _baseline(method, sim, rend, v, x0, lp, seed, obs, out, progress, sysid_fit="search"):
    from liphys.stages.baselines import NeuroFluidFit, SysIDFit

    cfg = replace(lp.neurofluid if method == "neurofluid" else lp.sysid, seed=seed)
    if method in PROPERTY_FITS and sysid_fit == "search":
        from liphys.stages.baselines import sysid_search

        metrics = sysid_search(sim, rend, v, x0, cfg, obs, run=out / method)
    else:
        cls = NeuroFluidFit if method == "neurofluid" else SysIDFit
        fit = cls(sim, rend, v, x0, cfg, obs, run=out / method)
        metrics = fit.fit(progress)
        if method == "neurofluid":
            return fit.sim, {method: metrics}
    props = (float(metrics["viscosity"]), float(metrics["density"]))
    learned = type(sim)(replace(sim.config, fixed_properties=props))
    learned.load_state_dict(sim.state_dict())
    return learned, {method: metrics, "properties": fitted_properties(sim, *props)}


def fitted_properties(sim, nu: float, rho: float) -> dict:
    """``fluid.json``'s ``properties`` of a fitted ν and ρ. For the MPM also the bulk
    modulus they amount to: a single fluid's motion depends on κ and ρ only through
    κ / ρ (the pressure's acceleration), so fitting ρ under the MPM's fixed κ is fitting
    κ in log space at water's density, PAC-NeRF's second parameter; ``bulk_modulus`` is
    that κ (Pa, for ρ = 1000 kg/m³) and ``sound_speed`` its c = sqrt(κ / 1000)."""
    out = {"viscosity": float(nu), "density": float(rho)}
    if sim.config.kind == "mpm":
        c = sim.config.mpm_sound_speed * math.sqrt(1000.0 / float(rho))
        out.update(bulk_modulus=1000.0 * c * c, sound_speed=c)
    return out


def _default_frames(lp: LearnPreset, v: VideoFolder) -> int:
    return v.n_frames if lp.frames is None else min(lp.frames, v.n_frames)


def write_adapted(path: Path, sim, source, meta: dict) -> Path:
    """The adapted simulator as a Stage A checkpoint (``load_simulator`` reads it)."""
    from liphys.store.checkpoint import save_checkpoint

    return save_checkpoint(
        path,
        {
            "kind": "simulator",
            "model_kind": sim.config.kind,
            "model_config": sim.config.to_dict(),
            "model": {k: v.detach().clone() for k, v in sim.state_dict().items()},
            "step": int(meta.get("step", 0)),
            "adapted_from": str(source),
            "versions": {"torch": str(torch.__version__)},
        },
    )


def is_particle_file(path) -> bool:
    """Whether ``learn``'s input is a particle split file rather than a video folder."""
    p = Path(path)
    return p.is_file() and p.suffix in (".h5", ".hdf5")


def learn_particles(
    particles,
    simulator,
    out,
    scene: str | None = None,
    preset: str = "small",
    frames: int | None = None,
    gradients: str | None = None,
    seed: int = 0,
    progress: bool = True,
    method: str = "ours",
    stage_b: dict | None = None,
    stage_c: dict | None = None,
    horizon: int | None = None,
) -> dict:
    """``liphys learn PARTICLES.h5``: learn a fluid from one scene's particles instead of
    a video. Its first frame (positions and velocities) starts every rollout; frames
    ``1 .. frames-1`` are observed. ``ours``: Stage B (a per-particle posterior) and then
    Stage C, each with the particle error (one-to-one, ``stage_b.ParticleError``) in
    place of the photometric one; ``no_stage_b`` and ``neurofluid`` as for a video;
    ``sysid``: the viscosity a frozen Sys-ID model needs to reproduce the particles
    (``stages.identify.identify_viscosity``, a bracketing search over its training
    range, by multiple shooting: pieces of ``horizon`` frames each from the true frames
    before it, default ``identify.SHOOTING_HORIZON`` for ``sysid`` and 0, one rollout
    from the first frame, for ``pacnerf``). Resumable like ``learn``; returns
    ``fluid.json``'s content."""
    from liphys.stages.stage_a import load_simulator
    from liphys.stages.stage_b import ParticleObservation, check_latent_search, check_simulator

    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    out = Path(out)
    lp = learn_preset(preset)
    b_cfg = replace(lp.stage_b, seed=seed)
    if gradients is not None:
        b_cfg = replace(b_cfg, gradients=gradients)
    c_cfg = replace(lp.stage_c_particles or lp.stage_c, seed=seed)
    b_cfg, c_cfg = overridden(b_cfg, stage_b), overridden(c_cfg, stage_c)
    if horizon is not None and method not in PROPERTY_FITS:
        raise ConfigError(
            f"--sysid-horizon is for the viscosity fits ({', '.join(PROPERTY_FITS)}), "
            f"not --method {method}"
        )
    if method in PROPERTY_FITS:
        from liphys.stages.identify import SHOOTING_HORIZON, check_horizon

        # PAC-NeRF's MPM restarts its affine and deformation state at every piece, so its
        # fit stays one rollout unless asked (its figures were measured so)
        horizon = check_horizon((SHOOTING_HORIZON if method == "sysid" else 0)
                                if horizon is None else horizon)  # fmt: skip
    sim, sim_meta = load_simulator(simulator)
    sim = _method_simulator(sim, method)
    check_simulator(sim, None, _CHECK[method])
    if method == "ours":
        check_latent_search(sim, b_cfg)
    obs = ParticleObservation(particles, scene, frames, at_most=lp.frames)
    obs.check(sim)
    request = {
        "particles": str(Path(particles).resolve()),
        "scene": obs.scene,
        "simulator": str(simulator),
        "preset": preset,
        "frames": obs.n_frames,
        "method": method,
        "stage_b": asdict(b_cfg),
        "stage_c": asdict(c_cfg),
    }
    if method in PROPERTY_FITS:
        request["horizon"] = horizon
    _claim(out, request)
    done = out / "fluid.json"
    if done.is_file():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    frames_obs = list(range(1, obs.n_frames))
    if method == "ours":
        from liphys.stages.stage_b import StageB, load_posterior
        from liphys.stages.stage_c import StageC

        b = StageB(headroom(sim, b_cfg), None, obs, None, b_cfg, frames_obs,
                   run=out / "stage_b").fit(progress)  # fmt: skip
        learned = headroom(load_simulator(simulator)[0], b_cfg)
        target = load_posterior(out / "stage_b")
        sc = StageC(learned, None, obs, None, target, c_cfg, frames_obs, run=out / "stage_c")
        result = {"stage_b": b, "stage_c": sc.fit(progress)}
    elif method == "no_stage_b":
        learned, result = _no_stage_b(sim, None, obs, None, c_cfg, frames_obs, out, progress)
    elif method == "neurofluid":
        from liphys.stages.baselines import NeuroFluidFit

        cfg = replace(lp.neurofluid, seed=seed)
        fit = NeuroFluidFit(sim, None, obs, None, cfg, frames_obs, run=out / method)
        result = {method: fit.fit(progress)}
        learned = fit.sim
    else:
        learned, result = _identify(sim, obs, method, horizon)
    write_adapted(out / "simulator.pt", learned, simulator, sim_meta)
    fluid = {
        "format": FLUID_FORMAT,
        "request": request,
        "observed": "particles",
        "particle_radius": sim.config.particle_radius,
        "n_particles": int(obs.positions.shape[1]),
        "observed_frames": [frames_obs[0], frames_obs[-1]],
        **result,
        "seconds_this_call": round(time.perf_counter() - t0, 2),
    }
    write_json_atomic(done, fluid)
    return fluid


def _identify(sim, obs, method: str = "sysid", horizon: int | None = None) -> tuple:
    """``--method sysid`` (or ``pacnerf``) from particles: the fitted viscosity, at the
    middle density (``horizon``: by multiple shooting)."""
    import math

    from liphys.stages.identify import identify_viscosity

    (nu,) = identify_viscosity(sim, [obs.sequence()], n_given=1, horizon=horizon)
    rho = math.sqrt(sim.config.density_range[0] * sim.config.density_range[1])
    learned = type(sim)(replace(sim.config, fixed_properties=(nu, rho)))
    learned.load_state_dict(sim.state_dict())
    props = fitted_properties(sim, nu, rho)
    return learned, {method: {"viscosity": nu, "density": rho}, "properties": props}


def sysid_sweep(
    fluid, simulator, viscosities, density: float = 1000.0, rays: int = 2048, progress=True
) -> dict:
    """Which viscosity best explains a fluid's video? The photometric error, on fixed
    rays of every observed frame, of a Sys-ID model's rollout from the fluid's first
    frame through its warmed-up renderer, for each given viscosity (no fitting, so no
    gradient noise: the error curve itself)."""
    from liphys.progress import tqdm
    from liphys.stages.baselines import SysIDFit
    from liphys.stages.stage_a import load_simulator
    from liphys.stages.stage_b import StageBConfig

    info, video, x0, rend = fluid_inputs(fluid)
    sim, _ = load_simulator(simulator)
    a, b = info["observed_frames"]
    fit = SysIDFit(sim, rend, video, x0, StageBConfig(iterations=1), list(range(a, b + 1)))
    rows = []
    for nu in tqdm(list(viscosities), desc="viscosity sweep", disable=not progress):
        with torch.no_grad():
            fit.trained.log_nu.fill_(math.log(nu))
            fit.trained.log_rho.fill_(math.log(density))
        rows.append({"viscosity": float(nu), "photometric": fit.evaluate(rays)["photometric"]})
    best = min(rows, key=lambda r: r["photometric"])
    return {"fluid": str(fluid), "simulator": str(simulator), "density": density,
            "rays_per_frame": rays, "rows": rows, "best_viscosity": best["viscosity"]}  # fmt: skip
