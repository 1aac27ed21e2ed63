"""Run one scene in SPlisHSPlasH: ``python -m liphys.sph.worker JOB.json``.

The job file (written by ``liphys.sph.runner``) names the scene, the solver settings,
the shared solver folder (meshes and SPlisHSPlasH's volume-map cache) and the result
path. The worker writes the result atomically as ``.npz`` and exits 0, or prints the
reason to stderr and exits non-zero. Frames are recorded at exactly t = k / fps: the
solver step that would cross a frame time is shortened to end on it.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from liphys.scenes import make_container
from liphys.scenes.scene import SceneSpec
from liphys.sph.settings import SolverSettings

EXIT_SOLVER = 3  # the solver ran but produced something unusable (NaN, lost particles)


def write_pda(path: Path, positions: np.ndarray) -> None:
    """Partio's ASCII particle format, which SPlisHSPlasH reads as a particle file.

    ``%.9g`` round-trips float32 exactly, and SPlisHSPlasH stores positions in float32.
    """
    with open(path, "w") as fh:
        fh.write(f"ATTRIBUTES\n position\nTYPES\n V\nNUMBER_OF_PARTICLES: {len(positions)}\n")
        fh.write("BEGIN DATA\n")
        np.savetxt(fh, positions.astype(np.float32), fmt="%.9g")


def map_resolution(lo, hi, radius: float, cell: float) -> list[int]:
    """Volume-map cells per axis for a wall spanning ``[lo, hi]`` at cell size ``cell``."""
    # SPlisHSPlasH pads the map's domain by the kernel support on every side.
    ext = np.asarray(hi, float) - np.asarray(lo, float) + 8 * radius
    return [max(int(np.ceil(e / cell)), 4) for e in ext]


def scene_json(
    spec: SceneSpec, settings: SolverSettings, mesh_dir: Path, particle_files: list[Path]
) -> dict:
    """The SPlisHSPlasH scene description (2.16+ format: namespaced solver blocks)."""
    container = make_container(spec.container)
    r = spec.particle_radius
    rigid = []
    for name, v, _f, invert in container.meshes():
        cell = 1.0 / settings.map_cells_per_metre
        if not invert:  # the slender pillar: resolve its radius with a few cells
            cell = min(cell, container.pillar_radius / 2)
        rigid.append(
            {
                "geometryFile": str(mesh_dir / f"{name}.obj"),
                "isDynamic": False,
                "isWall": True,
                "mapInvert": invert,
                "mapThickness": 0.0,
                "mapResolution": map_resolution(v.min(0), v.max(0), r, cell),
            }
        )
    materials, fluids = [], []
    for i, (b, pf) in enumerate(zip(spec.bodies, particle_files, strict=True)):
        materials.append(
            {
                "id": f"fluid{i}",
                "density0": float(b.density),
                "viscosityMethod": settings.viscosity_method,
                "Standard viscosity": {"viscosity": float(b.viscosity)},
            }
        )
        fluids.append(
            {"id": f"fluid{i}", "particleFile": str(pf), "initialVelocity": list(b.velocity)}
        )
    return {
        "Configuration": {
            "particleRadius": r,
            "simulationMethod": 4,  # DFSPH
            "gravitation": list(settings.gravity),
            "timeStepSize": min(settings.max_time_step, 0.001),
            "cflMethod": 1,
            "cflFactor": settings.cfl_factor,
            "cflMaxTimeStepSize": settings.max_time_step,
            "cflMinTimeStepSize": settings.min_time_step,
            "boundaryHandlingMethod": 2,  # volume maps, Bender et al. 2019
            "enableZSort": False,  # the z-sort crashes this build, and it reorders particles
            "stopAt": 1e6,
            "enablePartioExport": False,
            "enableVTKExport": False,
            "DFSPH": {
                "maxIterations": settings.max_iterations,
                "maxError": settings.max_error,
                "maxIterationsV": settings.max_iterations_v,
                "maxErrorV": settings.max_error_v,
                "enableDivergenceSolver": True,
            },
        },
        "Materials": materials,
        "RigidBodies": rigid,
        "FluidModels": fluids,
    }


class _Recorder:
    """Time-step callback: shortens steps to land on frame times and copies frames."""

    def __init__(self, sph, base, models, n_frames: int, fps: float, n_total: int):
        self.tm = sph.TimeManager.getCurrent()
        self.base = base
        self.models = models
        self.fps = fps
        self.n_frames = n_frames
        self.pos = np.zeros((n_frames, n_total, 3), np.float32)
        self.vel = np.zeros((n_frames, n_total, 3), np.float32)
        self.times = np.zeros(n_frames, np.float64)
        self.k = 0
        self.saved_h = None
        self.steps = 0
        self.callback_s = 0.0
        self.min_h, self.max_h = np.inf, 0.0
        self.error: str | None = None
        self._t_prev = 0.0  # solver time after the previous step

    def target(self, k: int) -> float:
        # SPlisHSPlasH keeps time in float32: aim at the float32 nearest to k / fps.
        return float(np.float32(k / self.fps))

    def record(self, t: float) -> None:
        off = 0
        for fm in self.models:
            n = fm.numActiveParticles()
            self.pos[self.k, off : off + n] = fm.getFieldBuffer("position")[:n]
            self.vel[self.k, off : off + n] = fm.getFieldBuffer("velocity")[:n]
            off += n
        self.times[self.k] = t
        if not np.all(np.isfinite(self.pos[self.k])):
            self.error = f"non-finite particle positions at frame {self.k} (t = {t:.4f} s)"
        self.k += 1

    def __call__(self) -> None:
        t0 = time.perf_counter()
        self.steps += 1
        tm = self.tm
        t = tm.getTime()
        h_used = t - self._t_prev
        self._t_prev = t
        self.min_h, self.max_h = min(self.min_h, h_used), max(self.max_h, h_used)
        if t >= self.target(self.k) - 1e-5:
            self.record(t)
            if self.saved_h is not None:
                tm.setTimeStepSize(self.saved_h)
                self.saved_h = None
            if self.k >= self.n_frames or self.error:
                self.base.setValueFloat(self.base.STOP_AT, max(t * 0.5, 1e-9))
                self.callback_s += time.perf_counter() - t0
                return
        h = tm.getTimeStepSize()
        rem = self.target(self.k) - t
        if h >= rem:
            self.saved_h = self.saved_h if self.saved_h is not None else h
            tm.setTimeStepSize(rem)
        elif h > 0.5 * rem:  # split the rest evenly instead of leaving a sliver step
            self.saved_h = self.saved_h if self.saved_h is not None else h
            tm.setTimeStepSize(0.5 * rem)
        self.callback_s += time.perf_counter() - t0


def run_job(job: dict) -> dict:
    """Simulate the job's scene; returns statistics, writes the arrays to the result path."""
    from liphys.sph._load import load_pysplishsplash

    t_start = time.perf_counter()
    spec = SceneSpec.from_json(job["scene"])
    settings = SolverSettings(**{**job["settings"], "gravity": tuple(job["settings"]["gravity"])})
    mesh_dir = Path(job["solver_dir"])
    result = Path(job["result"])
    uid = result.stem
    positions0, body_index = spec.sample()
    particle_files = []
    for i in range(len(spec.bodies)):
        pf = mesh_dir / "jobs" / f"{uid}_fluid{i}.pda"
        write_pda(pf, positions0[body_index == i])
        particle_files.append(pf)
    scene_file = mesh_dir / f"scene_{uid}.json"
    scene = scene_json(spec, settings, mesh_dir, particle_files)
    scene_file.write_text(json.dumps(scene, indent=1))

    sph = load_pysplishsplash()
    base = sph.Exec.SimulatorBase()
    try:
        base.init(
            useGui=False,
            sceneFile=str(scene_file),
            outputDir=str(mesh_dir / "jobs" / f"{uid}_out"),
            useCache=True,
            initialPause=False,
        )
        recorder_ref: list = [None]
        base.setTimeStepCB(lambda: recorder_ref[0]())
        base.initSimulation()
        sim = sph.Simulation.getCurrent()
        sim.setValueBool(sim.ENABLE_Z_SORT, False)
        models = [sim.getFluidModel(i) for i in range(sim.numberOfFluidModels())]
        _check_setup(spec, models, positions0, body_index)
        rec = _Recorder(sph, base, models, spec.n_frames, spec.fps, len(positions0))
        recorder_ref[0] = rec
        t_init = time.perf_counter()
        rec.record(0.0)  # frame 0 is the initial state, before any step
        if job.get("warmup"):
            # One step is enough: the walls' volume maps are built (and cached) before it.
            rec.n_frames = rec.k
            base.setValueFloat(base.STOP_AT, 1e-9)
        if rec.k < spec.n_frames or job.get("warmup"):
            base.runSimulation()
        t_run = time.perf_counter()
    finally:
        scene_file.unlink(missing_ok=True)
        for pf in particle_files:
            pf.unlink(missing_ok=True)
    if rec.error:
        print(f"liphys worker: {rec.error}", file=sys.stderr)
        sys.exit(EXIT_SOLVER)
    if rec.k < spec.n_frames and not job.get("warmup"):
        print(
            f"liphys worker: solver stopped after {rec.k} of {spec.n_frames} frames",
            file=sys.stderr,
        )
        sys.exit(EXIT_SOLVER)
    container = make_container(spec.container)
    escaped = int(np.sum(~container.inside(rec.pos.reshape(-1, 3), margin=-spec.particle_radius)))
    stats = {
        "steps": rec.steps,
        "init_s": t_init - t_start,
        "run_s": t_run - t_init,
        "callback_s": rec.callback_s,
        "stepping_s": (t_run - t_init) - rec.callback_s,
        "min_step": float(rec.min_h) if rec.steps else 0.0,
        "max_step": float(rec.max_h),
        "escaped_particle_frames": escaped,
        "solver_version": _version(),
        "omp_threads": os.environ.get("OMP_NUM_THREADS", ""),
    }
    tmp = result.with_name(result.stem + ".partial.npz")
    with open(tmp, "wb") as fh:
        np.savez(
            fh,
            positions=rec.pos,
            velocities=rec.vel,
            frame_times=rec.times,
            body_index=body_index,
            stats=json.dumps(stats),
        )
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, result)
    return stats


def _check_setup(spec, models, positions0, body_index) -> None:
    """Fail loudly if SPlisHSPlasH did not load what we gave it."""
    if len(models) != len(spec.bodies):
        raise RuntimeError(f"solver has {len(models)} fluid models, scene has {len(spec.bodies)}")
    for i, (fm, b) in enumerate(zip(models, spec.bodies, strict=True)):
        n = fm.numActiveParticles()
        want = positions0[body_index == i].astype(np.float32)
        if n != len(want):
            raise RuntimeError(f"body {i}: solver loaded {n} particles, expected {len(want)}")
        got = np.asarray(fm.getFieldBuffer("position")[:n])
        if not np.array_equal(got, want):
            raise RuntimeError(f"body {i}: solver positions differ from the sampled particles")
        if abs(fm.getDensity0() - b.density) > 1e-3 * b.density:
            raise RuntimeError(f"body {i}: solver density {fm.getDensity0()} != {b.density}")
        vb = fm.getViscosityBase()
        nu = vb.getValueFloat(vb.VISCOSITY_COEFFICIENT)
        if abs(nu - b.viscosity) > 1e-5 * max(b.viscosity, 1e-3):
            raise RuntimeError(f"body {i}: solver viscosity {nu} != {b.viscosity}")


def _version() -> str:
    from importlib.metadata import version

    return version("pysplishsplash")


def main(argv: list[str] | None = None) -> int:
    from liphys.procs import die_with_parent

    die_with_parent()  # a killed generate takes its solver with it
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    run_job(job)
    return 0


if __name__ == "__main__":
    sys.exit(main())
