"""Transfer: run a learned simulator on a scene it was never trained or adapted on.

``simulate`` places a fluid body (Bunny, Sphere, Dam Break, Cuboid) in a container
(the default box or the pillar box) at the simulator's particle radius, or takes a
scene's true first frames from a particle file, rolls the simulator out and writes the
result as a one-scene split file (split ``rollout``) that ``liphys show``, ``liphys
info`` and ``liphys generate video`` read.

The simulator may be a Stage A run, a shipped name or a fluid learned from a video
(``liphys learn``): a learned fluid is the Stage A model with its prior learner adapted
to the video, so the hidden properties it saw travel with it into the new scene.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from liphys.data import ParticleFile, write_scene_file
from liphys.data.h5 import SceneRecord
from liphys.errors import ConfigError, warn_outside
from liphys.progress import tqdm
from liphys.scenes.containers import outside_fraction

BODIES = ("bunny", "sphere", "dambreak", "cuboid")


def container_label(container: str) -> str:
    """A container's name in scene names and seeds: a mesh by its file's stem and content
    (so a copied mesh places bodies alike), a built-in one by its name."""
    from liphys.scenes import make_container
    from liphys.scenes.mesh_container import is_mesh_path

    if is_mesh_path(container):
        return f"{Path(container).stem}-{make_container(container).fingerprint()}"
    return container


def _placed_body(body: str, container: str, radius: float, seed: int, scale, props):
    """One body placed as the evaluation sets place theirs (Appendix C.3): random
    rotation (a dam only about the vertical), scale and horizontal velocity."""
    from liphys.generate.recipes import _eval_body, _rng, _try_place

    if body not in BODIES:
        raise ConfigError(f"unknown body {body!r}; choose one of {', '.join(BODIES)}")
    density, viscosity = props
    rng = _rng(seed, f"simulate_{body}_{container_label(container)}", 0)
    mode = "wall" if body == "dambreak" else "air"
    # The evaluation sets' scales first; smaller ones where the body does not fit (the
    # Bunny beside the pillar).
    spans = [(scale, scale)] if scale is not None else [(0.8, 1.2), (0.5, 0.7), (0.3, 0.45)]
    last = None
    for span in spans:

        def draw(g, span=span):
            return [_eval_body(g, body, density, viscosity, scale=span)]

        try:
            return _try_place(rng, container, radius, draw, [mode], max_bottom=1.0)[0]
        except ConfigError as e:
            last = e
    raise ConfigError(f"{body} does not fit in {container}: {last}; try a smaller --scale")


def body_record(
    body: str,
    container: str,
    radius: float,
    fps: float,
    seed: int = 0,
    scale: float | None = None,
    viscosity: float = float("nan"),
    density: float = float("nan"),
    still: bool = False,
) -> SceneRecord:
    """The first frame of a new scene: ``body`` placed in ``container``."""
    from liphys.scenes import make_container

    # The placement's own checks want finite properties; unknown ones (a learned
    # fluid's) are stored as NaN.
    known = np.isfinite(viscosity) and np.isfinite(density)
    props = (density, viscosity) if known else (1000.0, 0.08)
    b = _placed_body(body, container, radius, seed, scale, props)
    x0 = b.sample(radius).astype(np.float32)
    n = len(x0)
    v0 = np.zeros_like(x0) if still else np.broadcast_to(np.float32(b.velocity), x0.shape)
    bp, bn = make_container(container).boundary_particles(radius)
    return SceneRecord(
        name=f"{body}_{container_label(container)}",
        positions=x0[None],
        velocities=np.array(v0, np.float32)[None],
        frame_times=np.zeros(1),
        body_index=np.zeros(n, np.int16),
        viscosity=np.full(n, viscosity, np.float32),
        density=np.full(n, density, np.float32),
        boundary_positions=np.asarray(bp, np.float32),
        boundary_normals=np.asarray(bn, np.float32),
        attrs={
            "particle_radius": radius,
            "container": container,
            "fps": fps,
            "dt": 1.0 / fps,
            "n_particles": n,
            "bodies": [
                {
                    "body": b.body,
                    "scale": b.scale,
                    "velocity": list(map(float, b.velocity)),
                    "viscosity": float(viscosity),
                    "density": float(density),
                }
            ],
            "seed": seed,
        },
    )


def scene_record(path, name: str | None = None) -> SceneRecord:
    """A scene's true record from a particle split file (default: its first scene)."""
    with ParticleFile(path) as pf:
        if not pf.scenes:
            raise ConfigError(f"{path}: holds no scenes")
        if name is None:
            name = pf.scenes[0]
        elif name not in pf.scenes:
            shown = ", ".join(pf.scenes[:5]) + (" ..." if len(pf.scenes) > 5 else "")
            raise ConfigError(f"{path}: no scene {name!r}; it has {shown}")
        return pf.read(name)


def _item(rec: SceneRecord, given: int) -> dict:
    return {
        "pos": torch.from_numpy(np.asarray(rec.positions[:given], np.float32)),
        "vel": torch.from_numpy(np.asarray(rec.velocities[:given], np.float32)),
        "box": torch.from_numpy(np.asarray(rec.boundary_positions, np.float32)),
        "box_normals": torch.from_numpy(np.asarray(rec.boundary_normals, np.float32)),
        "viscosity": torch.from_numpy(np.asarray(rec.viscosity, np.float32)),
        "density": torch.from_numpy(np.asarray(rec.density, np.float32)),
        "body_index": torch.from_numpy(np.asarray(rec.body_index, np.int64)),
    }


def run_scene(
    sim, rec: SceneRecord, frames: int, given: int = 1, sample: bool = True, seed: int = 0,
    progress: bool = False,
) -> SceneRecord:  # fmt: skip
    """``frames`` frames of ``rec`` under ``sim``: its first ``given`` frames, then the
    simulator's steps. The record's particle radius and frame rate must be the model's."""
    r = float(rec.attrs["particle_radius"])
    if not sim.config.fits_radius(r):
        raise ConfigError(
            f"the scene's particle radius is {r:g} m, the simulator's "
            f"{sim.config.particle_radius:g} m; simulate at the model's radius"
        )
    dt = float(rec.attrs["dt"])
    if abs(dt - sim.config.dt) > 1e-6 * sim.config.dt:
        raise ConfigError(f"the scene steps {dt:g} s, the simulator {sim.config.dt:g} s")
    if not 1 <= given <= rec.n_frames:
        raise ConfigError(f"--given {given}: the scene has {rec.n_frames} frames")
    if frames <= given:
        raise ConfigError(f"--frames {frames} must exceed the {given} given frame(s)")
    fixed = getattr(sim.config, "fixed_properties", None)
    if sim.config.kind == "sysid" and fixed is None and not np.isfinite(rec.viscosity).all():
        raise ConfigError(
            "a Sys-ID simulator needs the fluid's viscosity and density; give --viscosity "
            "and --density"
        )
    gen = torch.Generator(sim.device).manual_seed(seed)
    t0 = time.perf_counter()
    with tqdm(total=frames - given, desc="simulate", unit="frame", disable=not progress) as bar:
        (traj,) = sim.rollout(
            [_item(rec, given)], given, frames - given, sample, progress=bar, generator=gen
        )
    pos = traj.numpy().astype(np.float32)
    vel = np.zeros_like(pos)
    vel[:given] = rec.velocities[:given]
    vel[given:] = (pos[given:] - pos[given - 1 : -1]) / dt
    return SceneRecord(
        name=rec.name,
        positions=pos,
        velocities=vel,
        frame_times=np.arange(frames) * dt,
        body_index=rec.body_index,
        viscosity=rec.viscosity,
        density=rec.density,
        boundary_positions=rec.boundary_positions,
        boundary_normals=rec.boundary_normals,
        attrs={
            **{k: v for k, v in rec.attrs.items() if k not in ("solver", "spec")},
            "n_frames": frames,
            "given_frames": given,
            "sampled": bool(sample),
            "seconds": round(time.perf_counter() - t0, 3),
        },
    )


def simulate(
    model,
    out,
    body: str | None = None,
    container: str = "box",
    frames: int = 60,
    scene: str | None = None,
    scene_name: str | None = None,
    given: int = 1,
    seed: int = 0,
    scale: float | None = None,
    viscosity: float = float("nan"),
    density: float = float("nan"),
    sample: bool = True,
    progress: bool = True,
) -> Path:
    """Simulate a new scene with ``model`` (a run folder, checkpoint, shipped name or
    learned fluid) and write it to ``out`` (a one-scene split file)."""
    from liphys.stages.stage_a import load_simulator

    if (body is None) == (scene is None):
        raise ConfigError("give either --body (a new scene) or --scene DATA.h5 (a true start)")
    out = Path(out)
    if out.suffix != ".h5":
        raise ConfigError(f"--out {out}: the output is a particle file; name it *.h5")
    sim, meta = load_simulator(model)
    if body is not None:
        rec = body_record(
            body, container, sim.config.particle_radius, 1.0 / sim.config.dt, seed, scale,
            viscosity, density,
        )  # fmt: skip
        if given != 1:
            raise ConfigError("a new scene has one given frame; --given needs --scene")
    else:
        from liphys.data.files import split_path

        rec = scene_record(split_path(scene, "test"), scene_name)
    res = run_scene(sim, rec, frames, given, sample, seed, progress)
    share = outside_fraction(
        res.positions[-1], res.boundary_positions, float(res.attrs["particle_radius"])
    )
    res.attrs["outside_fraction"] = share
    warn_outside(share, f"simulate {model}")
    res.attrs["method"] = str(model)
    res.attrs["model_kind"] = sim.config.kind
    out.parent.mkdir(parents=True, exist_ok=True)
    write_scene_file(out, "rollout", res)
    return out
