"""``liphys generate video``: a multi-view ground-truth video of one simulated scene.

Each frame's particles become a splashsurf surface, rendered by Mitsuba from a fixed
rig of cameras on the upper hemisphere. Frames render in parallel (one process each),
images are written atomically and a rerun skips frames already on disk.
``transforms.json`` is written last, so a folder without it is unfinished. The frames'
true particles go to ``truth_path(video)``, a standard particle split file beside the
folder, never inside it.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from liphys.cameras import Intrinsics, hemisphere_rig
from liphys.data.files import split_path
from liphys.data.h5 import ParticleFile, SceneRecord, write_scene_file
from liphys.data.video import VideoFolder, write_video_metadata
from liphys.errors import ConfigError
from liphys.presets import VisualPreset
from liphys.procs import pool_initializer
from liphys.progress import tqdm
from liphys.render.pbr import MATERIALS, reconstruct_surface, render_views, resolve_variant


def truth_path(video) -> Path:
    """Where a synthetic video's true particles live: ``VIDEO.particles.h5`` beside it."""
    v = Path(video)
    return v.with_name(v.name + ".particles.h5")


def image_name(t: int, view: int) -> str:
    return f"images/f{t:03d}_v{view:02d}.png"


@dataclass(frozen=True)
class VideoJob:
    t: int
    positions: np.ndarray
    radius: float
    cameras: list
    intr: Intrinsics
    spp: int
    material: str
    variant: str
    seed: int
    folder: Path


def scene_bounds(positions: np.ndarray, radius: float, container) -> tuple[np.ndarray, np.ndarray]:
    """The fluid's box over all frames, padded by 4 r, inside the container."""
    lo = positions.reshape(-1, 3).min(0) - 4 * radius
    hi = positions.reshape(-1, 3).max(0) + 4 * radius
    return np.maximum(lo, container.lo), np.minimum(hi, container.hi)


def rig_for(bounds, preset: VisualPreset, seed: int) -> tuple[list[np.ndarray], Intrinsics]:
    """Cameras around ``bounds`` whose field of view holds its bounding sphere."""
    lo, hi = bounds
    centre = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo))
    distance = 1.05 * r / math.sin(0.5 * math.radians(preset.fov_deg))
    intr = Intrinsics.from_fov(preset.fov_deg, preset.width, preset.height)
    return hemisphere_rig(preset.n_views, centre, distance, seed=seed), intr


def _init_worker(variant: str, threads: int) -> None:
    from liphys.render.pbr import set_variant

    set_variant(variant, threads=threads)


def _save_png(path: Path, img: np.ndarray) -> None:
    import imageio.v3 as iio

    from liphys.data.files import write_bytes_atomic

    data = iio.imwrite(
        "<bytes>", (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8), extension=".png"
    )
    write_bytes_atomic(path, data, path.with_name(path.stem + ".partial.png"))


def render_frame(job: VideoJob) -> int:
    """Reconstruct and render one frame's views; returns the frame index."""
    v, f, n = reconstruct_surface(job.positions, job.radius)
    images = render_views(
        v,
        f,
        n,
        job.cameras,
        job.intr,
        job.spp,
        job.material,
        job.seed * 100_003 + job.t,
        job.variant,
    )
    for k, img in enumerate(images):
        _save_png(job.folder / image_name(job.t, k), img)
    return job.t


RECIPE = ".video-recipe.json"


def _claim_video_folder(out: Path, recipe: dict) -> None:
    """Frames on disk are reused only by the same recipe: a folder holding another video
    (or anything else) is refused rather than mixed."""
    from liphys.data.files import write_json_atomic
    from liphys.procs import holds_files

    mine = json.loads(json.dumps(recipe))
    rpath = out / RECIPE
    if rpath.is_file():
        try:
            old = json.loads(rpath.read_text())
        except ValueError:
            old = None
        if old != mine:
            raise ConfigError(
                f"{out} holds another video (scene, preset, material, variant or seed differ); "
                "choose another --out, or repeat the command that made it to resume it"
            )
        return
    if out.is_dir() and holds_files(out):
        raise ConfigError(
            f"{out} is not empty and was not made by liphys generate video; choose an empty "
            "or new --out so nothing there is overwritten"
        )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(rpath, mine)


def generate_video(
    data,
    out,
    preset: VisualPreset,
    scene: str | None = None,
    split: str = "test",
    material: str = "dyed",
    variant: str = "auto",
    workers: int = 2,
    seed: int = 0,
    progress: bool = True,
    exact_frames: bool = False,
) -> VideoFolder:
    """Render ``preset.n_frames`` frames of one scene into the video folder ``out`` (all
    the scene has, where it has fewer; ``exact_frames``: refuse a scene that has fewer,
    as for an explicit ``--frames``)."""
    if material not in MATERIALS:
        raise ConfigError(f"unknown material {material!r}; choose {', '.join(MATERIALS)}")
    variant = resolve_variant(variant)
    from liphys.scenes.containers import make_container

    path = split_path(data, split) if Path(data).is_dir() else Path(data)
    with ParticleFile(path) as pf:
        if not pf.scenes:
            raise ConfigError(f"{path}: holds no scenes")
        name = scene or pf.scenes[0]
        rec = pf.read(name)
    if exact_frames and rec.n_frames < preset.n_frames:
        raise ConfigError(
            f"{path}: scene {name} has {rec.n_frames} frames, fewer than --frames "
            f"{preset.n_frames}; give --frames {rec.n_frames} or fewer"
        )
    n_frames = min(preset.n_frames, rec.n_frames)
    radius = float(rec.attrs["particle_radius"])
    pos = rec.positions[:n_frames]
    container = make_container(rec.attrs["container"])
    bounds = scene_bounds(pos, radius, container)
    cameras, intr = rig_for(bounds, preset, seed)

    out = Path(out)
    _claim_video_folder(
        out,
        {
            "positions_sha256": hashlib.sha256(np.ascontiguousarray(pos).tobytes()).hexdigest(),
            "particle_radius": radius,
            "scene": name,
            "preset": asdict(preset),
            "material": material,
            "variant": variant,
            "seed": seed,
        },
    )
    (out / "images").mkdir(parents=True, exist_ok=True)
    jobs = [
        VideoJob(t, pos[t], radius, cameras, intr, preset.spp, material, variant, seed, out)
        for t in range(n_frames)
        if not all((out / image_name(t, k)).is_file() for k in range(preset.n_views))
    ]
    bar = tqdm(
        total=n_frames,
        initial=n_frames - len(jobs),
        desc="render",
        unit="frame",
        disable=not progress,
    )
    if workers <= 1 or len(jobs) <= 1:
        from liphys.render.pbr import set_variant

        set_variant(variant)
        for job in jobs:
            render_frame(job)
            bar.update()
    else:
        # Frames in parallel; the cores left over (fewer frames than workers) go to Mitsuba.
        n_proc = min(workers, len(jobs))
        threads = max(1, (os.cpu_count() or 1) // n_proc)
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            n_proc,
            ctx,
            # bound to this process first: a killed generate video takes its renderers along
            initializer=pool_initializer,
            initargs=(os.getpid(), "liphys.render.video:_init_worker", variant, threads),
        ) as ex:
            for _ in ex.map(render_frame, jobs):
                bar.update()
    bar.close()

    # Truth first, metadata last: a folder with transforms.json is complete.
    truth = SceneRecord(
        name=name,
        positions=pos,
        velocities=rec.velocities[:n_frames],
        frame_times=rec.frame_times[:n_frames],
        body_index=rec.body_index,
        viscosity=rec.viscosity,
        density=rec.density,
        boundary_positions=rec.boundary_positions,
        boundary_normals=rec.boundary_normals,
        attrs={**rec.attrs, "n_frames": n_frames, "source": str(path)},
    )
    write_scene_file(truth_path(out), "video", truth)
    views = [
        (image_name(t, k), cameras[k], t / max(n_frames - 1, 1))
        for t in range(n_frames)
        for k in range(preset.n_views)
    ]
    info = {
        "particle_radius": radius,
        "bounds": [bounds[0].tolist(), bounds[1].tolist()],
        "container": rec.attrs["container"],
        "container_box": [list(container.lo), list(container.hi)],
        "fps": float(rec.attrs.get("fps", 50.0)),
        "n_frames": n_frames,
        "background": [1.0, 1.0, 1.0],
        "material": material,
        "mitsuba_variant": variant,
        "spp": preset.spp,
        "source_scene": name,
    }
    write_video_metadata(out, intr, views, info)
    return VideoFolder(out)
