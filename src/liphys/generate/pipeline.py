"""The generator: run scene recipes through SPlisHSPlasH into split files, resumably.

Output folder layout::

    OUT/dataset.json        what this folder holds (recipe, preset, seed, splits, status)
    OUT/<split>.h5          one file per split, written when all its scenes are done
    OUT/.scenes/<split>/    finished scenes (one file each) until their split is assembled

Every file is written to a temporary name and renamed, so a kill at any moment leaves
only whole scenes behind; running the same command again skips them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from liphys import __version__
from liphys.data.files import write_json_atomic
from liphys.data.h5 import FORMAT_NAME, SceneRecord, assemble_split, write_scene_file
from liphys.errors import DatasetError
from liphys.presets import GeneratePreset
from liphys.procs import holds_files
from liphys.progress import tqdm
from liphys.scenes import make_container
from liphys.scenes.scene import SceneSpec
from liphys.sph.runner import SceneFailure, SceneResult, SolverRunner
from liphys.sph.settings import SolverSettings

MANIFEST = "dataset.json"
TIMINGS = "timings.jsonl"
TIMING_KEYS = ("init_s", "run_s", "callback_s", "stepping_s")


@dataclass
class GenerationSummary:
    out: Path
    kind: str
    scenes_ok: int = 0
    scenes_failed: int = 0
    scenes_skipped: int = 0
    particles: int = 0
    frames: int = 0
    wall_s: float = 0.0
    solver_s: float = 0.0
    maps_built: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    splits: dict = field(default_factory=dict)

    def table(self) -> str:
        rate = self.solver_s / max(self.scenes_ok, 1)
        lines = [
            f"dataset   {self.out} ({self.kind})",
            f"scenes    {self.scenes_ok} simulated, {self.scenes_skipped} already done, "
            f"{self.scenes_failed} failed",
            f"particles {self.particles:,} over {self.frames:,} frames (simulated now)",
            f"time      {self.wall_s:.1f} s wall, {self.solver_s:.1f} s in the solver "
            f"({rate:.2f} s per scene)",
        ]
        for c, r, s in self.maps_built:
            lines.append(f"cache     built the volume maps of {c!r} at r={r:g} in {s:.1f} s")
        for split, info in self.splits.items():
            lines.append(f"split     {split}.h5: {info['scenes']} scenes, {info['failed']} failed")
        for name, err in self.failures:
            lines.append(f"FAILED    {name}: {err}")
        return "\n".join(lines)


def _recipe_hash(
    kind: str,
    preset: GeneratePreset,
    seed: int,
    settings: SolverSettings,
    specs: dict[str, list[SceneSpec]],
) -> str:
    h = hashlib.sha256()
    h.update(json.dumps([kind, asdict(preset), seed, settings.to_dict()], sort_keys=True).encode())
    for split in sorted(specs):
        for s in specs[split]:
            h.update(s.to_json().encode())
    return h.hexdigest()[:16]


def _claim_folder(out: Path, manifest: dict) -> dict | None:
    """Refuse a folder that holds something else; return the existing manifest, if any."""
    if not out.exists():
        out.mkdir(parents=True)
        return None
    if not out.is_dir():
        raise DatasetError(f"{out} exists and is not a folder; choose another --out")
    mpath = out / MANIFEST
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(
                f"{mpath} is damaged ({e}); remove the folder or pick another --out"
            ) from e
        if old.get("format") != FORMAT_NAME:
            raise DatasetError(f"{out} holds something that is not a liphys dataset ({mpath})")
        if old.get("recipe_hash") != manifest["recipe_hash"]:
            raise DatasetError(
                f"{out} already holds another dataset ({old.get('kind')}, preset "
                f"{old.get('preset_name')!r}, seed {old.get('seed')}); the requested one differs "
                "(kind, preset, seed, overrides or solver settings). Choose an empty --out, or "
                "repeat the original command to resume it"
            )
        return old
    if holds_files(out):
        raise DatasetError(
            f"{out} is not empty and holds no liphys dataset ({MANIFEST} missing); "
            "choose an empty or new --out so nothing there is overwritten"
        )
    return None


def scene_record(res: SceneResult, settings: SolverSettings | None = None) -> SceneRecord:
    """The stored form of a finished simulation."""
    spec = res.spec
    bp, bn = make_container(spec.container).boundary_particles(spec.particle_radius)
    visc = np.array([b.viscosity for b in spec.bodies], np.float32)[res.body_index]
    dens = np.array([b.density for b in spec.bodies], np.float32)[res.body_index]
    bodies = [
        {
            "body": b.body,
            "params": b.params,
            "viscosity": b.viscosity,
            "density": b.density,
            "scale": b.scale,
            "rotation": b.rotation,
            "translation": b.translation,
            "velocity": b.velocity,
            "n_particles": int(np.sum(res.body_index == i)),
        }
        for i, b in enumerate(spec.bodies)
    ]
    attrs = {
        "particle_radius": spec.particle_radius,
        "fps": spec.fps,
        "dt": spec.dt,
        "n_frames": spec.n_frames,
        "n_particles": int(res.positions.shape[1]),
        "container": spec.container,
        "seed": spec.seed,
        "spec": spec.to_json(),
        "bodies": json.dumps(bodies),
        "solver": json.dumps(
            {
                "name": "SPlisHSPlasH DFSPH (pysplishsplash)",
                "version": res.stats.get("solver_version"),
                "settings": settings.to_dict() if settings is not None else None,
                # Deterministic run statistics only: the file is the same for the same
                # seed. Timings go to OUT/timings.jsonl.
                "stats": {k: v for k, v in res.stats.items() if k not in TIMING_KEYS},
            }
        ),
        "liphys_version": __version__,
    }
    return SceneRecord(
        spec.name,
        res.positions,
        res.velocities,
        res.frame_times,
        res.body_index,
        visc,
        dens,
        bp,
        bn,
        attrs,
    )


def generate(
    out: Path,
    kind: str,
    preset_name: str,
    preset: GeneratePreset,
    specs: dict[str, list[SceneSpec]],
    seed: int,
    workers: int = 1,
    settings: SolverSettings | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
) -> GenerationSummary:
    """Simulate every scene of ``specs`` (split -> scenes) into ``out``; resumes."""
    out = Path(out)
    settings = settings or SolverSettings(map_cells_per_metre=preset.map_cells_per_metre)
    for split in specs.values():
        for s in split:
            s.validate()
    manifest = {
        "format": FORMAT_NAME,
        "kind": kind,
        "preset_name": preset_name,
        "preset": asdict(preset),
        "seed": seed,
        "solver_settings": settings.to_dict(),
        "recipe_hash": _recipe_hash(kind, preset, seed, settings, specs),
        "liphys_version": __version__,
        "splits": {k: {"scenes": len(v)} for k, v in specs.items()},
        "status": "in-progress",
    }
    runner = SolverRunner(settings, cache_dir=cache_dir, workers=workers)  # validates first
    _claim_folder(out, manifest)
    write_json_atomic(out / MANIFEST, manifest)
    summary = GenerationSummary(out=out, kind=kind)
    t0 = time.perf_counter()

    todo: list[tuple[str, SceneSpec]] = []
    for split, scenes in specs.items():
        if (out / f"{split}.h5").exists():
            summary.scenes_skipped += len(scenes)
            continue
        sdir = out / ".scenes" / split
        sdir.mkdir(parents=True, exist_ok=True)
        for p in sdir.glob("*.partial"):
            p.unlink()  # a scene file that was being written when the run was killed
        for s in scenes:
            if (sdir / f"{s.name}.h5").exists():
                summary.scenes_skipped += 1
            else:
                todo.append((split, s))

    summary.maps_built = runner.prepare([s for _, s in todo])
    split_of = {id(s): split for split, s in todo}
    bar = tqdm(
        total=len(todo),
        desc=f"generate {kind}",
        unit="scene",
        disable=not progress,
        dynamic_ncols=True,
    )
    try:
        for res in runner.run_many([s for _, s in todo]):
            split = split_of[id(res.spec)]
            path = out / ".scenes" / split / f"{res.spec.name}.h5"
            if isinstance(res, SceneFailure):
                summary.scenes_failed += 1
                summary.failures.append((res.spec.name, res.error))
                write_scene_file(
                    path,
                    split,
                    failed=(
                        res.spec.name,
                        {"error": res.error, "log": res.log, "spec": res.spec.to_json()},
                    ),
                )
                bar.write(f"FAILED {res.spec.name}: {res.error}")
            else:
                write_scene_file(path, split, scene_record(res, settings))
                with open(out / TIMINGS, "a") as fh:
                    timing = {k: res.stats[k] for k in TIMING_KEYS}
                    fh.write(
                        json.dumps(
                            {"scene": res.spec.name, "split": split, "wall_s": res.wall_s, **timing}
                        )
                        + "\n"
                    )
                summary.scenes_ok += 1
                summary.particles += int(res.positions.shape[1])
                summary.frames += int(res.positions.shape[0])
                summary.solver_s += float(res.stats["stepping_s"])
            bar.set_postfix(particles=f"{summary.particles:,}", failed=summary.scenes_failed)
            bar.update(1)
    finally:
        bar.close()

    for split, scenes in specs.items():
        target = out / f"{split}.h5"
        sdir = out / ".scenes" / split
        if not target.exists():
            files = [sdir / f"{s.name}.h5" for s in scenes]
            missing = [f for f in files if not f.exists()]
            if missing:
                raise DatasetError(f"{len(missing)} scenes of split {split!r} are missing")
            ok, failed = assemble_split(files, target, split)
            shutil.rmtree(sdir, ignore_errors=True)
        else:
            from liphys.data.h5 import ParticleFile

            with ParticleFile(target) as pf:
                ok, failed = len(pf.scenes), len(pf.failed)
        summary.splits[split] = {"scenes": ok, "failed": failed}
    shutil.rmtree(out / ".scenes", ignore_errors=True)
    manifest["splits"] = summary.splits
    manifest["status"] = "complete"
    write_json_atomic(out / MANIFEST, manifest)
    summary.wall_s = time.perf_counter() - t0
    return summary
