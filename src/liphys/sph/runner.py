"""Running scenes in worker processes: isolation, timeouts, the shared volume-map cache.

Each scene runs in its own ``python -m liphys.sph.worker`` process with
``OMP_NUM_THREADS=1``: a crash or a kill loses that scene only, and one thread makes
the solver bitwise reproducible. Parallelism is across scenes (``workers``).

SPlisHSPlasH caches a wall's volume map next to the scene file (``<dir>/Cache``),
keyed by mesh, particle radius and resolution. Building one takes seconds to minutes,
far more than a small scene's steps, so every scene's JSON lives in one shared solver
folder and each (container, radius) map is built once, under a file lock, before the
scenes that need it start.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from liphys.errors import ConfigError, SolverError
from liphys.procs import worker_env
from liphys.scenes import make_container
from liphys.scenes.containers import write_obj
from liphys.scenes.scene import BodyPlacement, SceneSpec
from liphys.sph.settings import SolverSettings


def default_cache_dir() -> Path:
    """``$LIPHYS_CACHE``, else ``$XDG_CACHE_HOME/liphys``, else ``~/.cache/liphys``."""
    if os.environ.get("LIPHYS_CACHE"):
        return Path(os.environ["LIPHYS_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "liphys"


@dataclass
class SceneResult:
    """A finished simulation: ``positions``/``velocities [T, N, 3] float32`` (m, m/s),
    ``frame_times [T]`` (s, solver clock), ``body_index [N]`` and worker ``stats``."""

    spec: SceneSpec
    positions: np.ndarray
    velocities: np.ndarray
    frame_times: np.ndarray
    body_index: np.ndarray
    stats: dict
    wall_s: float


@dataclass
class SceneFailure:
    """A scene the solver could not finish, with the reason and the worker's log tail."""

    spec: SceneSpec
    error: str
    log: str
    wall_s: float


class SolverRunner:
    """Runs ``SceneSpec``s in SPlisHSPlasH worker processes."""

    def __init__(
        self,
        settings: SolverSettings | None = None,
        cache_dir: Path | None = None,
        workers: int = 1,
        python: str = sys.executable,
    ):
        if workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {workers}")
        self.settings = settings or SolverSettings()
        # Absolute: SPlisHSPlasH resolves a relative scene path against its own folder.
        self.cache_dir = (Path(cache_dir) if cache_dir else default_cache_dir()).resolve()
        self.solver_dir = self.cache_dir / "sph"
        (self.solver_dir / "jobs").mkdir(parents=True, exist_ok=True)
        self.workers = workers
        self.python = python
        self._live: set[subprocess.Popen] = set()

    # -- the shared cache -------------------------------------------------------------
    def _write_meshes(self, container: str) -> None:
        for name, v, f, _inv in make_container(container).meshes():
            path = self.solver_dir / f"{name}.obj"
            if not path.exists():
                tmp = path.with_suffix(f".{uuid.uuid4().hex}.tmp")
                write_obj(tmp, v, f)
                os.replace(tmp, path)

    def prepare(self, specs: Iterable[SceneSpec]) -> list[tuple[str, float, float]]:
        """Build every (container, radius) volume map the scenes need that is not cached.

        Returns ``(container, radius, seconds)`` for each map built now.
        """
        needed = sorted({(s.container, s.particle_radius) for s in specs})
        built = []
        todo = []
        for container, radius in needed:
            self._write_meshes(container)
            if not self._marker(container, radius).exists():
                todo.append((container, radius))
        with ThreadPoolExecutor(max(1, min(self.workers, len(todo) or 1))) as pool:
            for out in pool.map(lambda cr: self._warm(*cr), todo):
                if out is not None:
                    built.append(out)
        return built

    def _marker(self, container: str, radius: float) -> Path:
        c = make_container(container)
        res = self.settings.map_cells_per_metre
        name = f"ready_{c.name}_{c.fingerprint()}_r{radius:.6g}_c{res:g}"
        return self.solver_dir / "Cache" / name

    def _warm(self, container: str, radius: float):
        marker = self._marker(container, radius)
        marker.parent.mkdir(parents=True, exist_ok=True)
        with open(marker.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another generator may be building it
            if marker.exists():
                return None
            c = make_container(container)
            lo, hi = np.asarray(c.lo), np.asarray(c.hi)
            # A small drop near a corner: enough for SPlisHSPlasH to build every map.
            corner = lo + 0.25 * (hi - lo)
            spec = SceneSpec(
                name=f"warmup_{container}",
                container=container,
                particle_radius=radius,
                bodies=[
                    BodyPlacement(
                        "cuboid",
                        {"size": [4 * radius] * 3},
                        0.01,
                        1000.0,
                        translation=corner.tolist(),
                    )
                ],
                n_frames=1,
            )
            t0 = time.perf_counter()
            out = self.run(spec, warmup=True)
            if isinstance(out, SceneFailure):
                raise SolverError(
                    f"building the volume map of {container!r} at radius {radius} failed: "
                    f"{out.error}\n{out.log}"
                )
            marker.write_text(json.dumps({"seconds": time.perf_counter() - t0}))
            return container, radius, time.perf_counter() - t0

    # -- one scene ----------------------------------------------------------------------
    def run(
        self,
        spec: SceneSpec,
        warmup: bool = False,
        on_start: Callable[[int], None] | None = None,
    ) -> SceneResult | SceneFailure:
        """Simulate one scene in a fresh worker process."""
        spec.validate()
        self._write_meshes(spec.container)
        uid = uuid.uuid4().hex[:12]
        jobs = self.solver_dir / "jobs"
        result = jobs / f"{uid}.npz"
        job = {
            "scene": spec.to_json(),
            "settings": self.settings.to_dict(),
            "solver_dir": str(self.solver_dir),
            "result": str(result),
            "warmup": warmup,
        }
        job_file = jobs / f"{uid}.json"
        job_file.write_text(json.dumps(job))
        env = worker_env(OMP_NUM_THREADS="1")  # the worker dies with this process
        t0 = time.perf_counter()
        with tempfile.TemporaryFile("w+") as log:
            proc = subprocess.Popen(
                [self.python, "-m", "liphys.sph.worker", str(job_file)],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
            self._live.add(proc)
            if on_start is not None:
                on_start(proc.pid)
            timed_out = False
            try:
                rc = proc.wait(timeout=self.settings.timeout_s)
            except subprocess.TimeoutExpired:
                timed_out = True
                _kill(proc)
                rc = proc.wait()
            finally:
                self._live.discard(proc)
            log.seek(0)
            text = log.read()
        wall = time.perf_counter() - t0
        job_file.unlink(missing_ok=True)
        _cleanup(jobs, uid)
        if timed_out:
            return SceneFailure(
                spec, f"timed out after {self.settings.timeout_s:g} s", _tail(text), wall
            )
        if rc != 0 or not result.exists():
            result.unlink(missing_ok=True)
            if rc < 0:
                reason = f"worker killed by signal {signal.Signals(-rc).name}"
            else:
                reason = _last_error(text) or f"worker exited with code {rc}"
            return SceneFailure(spec, reason, _tail(text), wall)
        with np.load(result) as z:
            out = SceneResult(
                spec=spec,
                positions=z["positions"],
                velocities=z["velocities"],
                frame_times=z["frame_times"],
                body_index=z["body_index"],
                stats=json.loads(str(z["stats"])),
                wall_s=wall,
            )
        result.unlink(missing_ok=True)
        return out

    def run_many(self, specs: list[SceneSpec]) -> Iterator[SceneResult | SceneFailure]:
        """Run scenes ``workers`` at a time; yields each outcome as it finishes."""
        self.prepare(specs)
        pool = ThreadPoolExecutor(self.workers)
        futures = [pool.submit(self.run, s) for s in specs]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            # Interrupted (Ctrl-C, an error, the caller stopped): start nothing more and
            # end the running workers, which live in their own sessions.
            for f in futures:
                f.cancel()
            self.abort()
            pool.shutdown(wait=True)

    def abort(self) -> None:
        """Kill every worker process this runner is waiting on."""
        for proc in list(self._live):
            _kill(proc)

    def with_settings(self, **changes) -> SolverRunner:
        return SolverRunner(
            replace(self.settings, **changes), self.cache_dir, self.workers, self.python
        )


def _kill(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def _cleanup(jobs: Path, uid: str) -> None:
    import shutil

    for p in jobs.glob(f"{uid}_*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _tail(text: str, n: int = 30) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


def _last_error(text: str) -> str | None:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("liphys worker:") or "Error" in line[:40]:
            return line.strip()
    return None
