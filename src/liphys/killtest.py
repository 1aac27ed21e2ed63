"""Kill a long command at random moments, rerun it, and check nothing changed.

The harness behind ``tests/test_robustness.py`` and ``benchmarks/kill_rerun.py``. For
one command it

1. runs it once uninterrupted into a reference folder and times it (as a new
   interpreter, or forked from a :class:`Forker` that has done the imports once);
2. runs it into a second folder, SIGKILLs only the top process at random moments (the
   workers must die with it: they are counted as orphans if they do not), and reruns
   the same command until it finishes;
3. compares the two folders file by file: HDF5 datasets and attributes, JSON, CSV
   rows, checkpoints tensor by tensor, images pixel by pixel, anything else byte by
   byte; wall-clock fields (``seconds``, ``wall_s``, ...) are left out. Bitwise with one
   thread; ``rtol`` states the tolerance otherwise;
4. checks that no temporary (``*.partial``, ``*.tmp``) is left and that nothing outside
   the output folder and the solver cache changed.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import random
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liphys.procs import LOCK_NAME

VOLATILE_KEYS = frozenset(
    {
        "seconds",
        "wall_s",
        "since",
        "started",
        "finished",
        "elapsed_s",
        "wall",
        "time_s",
        "seconds_this_call",
    }
)
"""JSON keys and CSV columns that hold wall-clock times (never compared)."""
IGNORED = (LOCK_NAME, "timings.jsonl", "*.log")
"""Files never compared: the lock, per-scene solver timings, logs."""
TEMPORARY = ("*.partial", "*.partial.*", "*.tmp", ".*.tmp")
ORPHAN_S = 1.0
"""A worker still alive this long after its parent was killed is an orphan (one bound
to its parent is gone within milliseconds)."""


@dataclass
class KillReport:
    """What happened to one command."""

    name: str
    reference_s: float
    kills: list[float] = field(default_factory=list)
    """Seconds after its start at which each killed attempt was killed."""
    finished_early: int = 0
    """Attempts that finished before their kill moment came."""
    reruns: int = 0
    orphans: int = 0
    differences: list[str] = field(default_factory=list)
    leftovers: list[str] = field(default_factory=list)
    outside: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.differences or self.leftovers or self.outside or self.orphans)

    def line(self) -> str:
        k = ", ".join(f"{t:.1f}" for t in self.kills)
        verdict = "same result" if self.ok else "DIFFERS"
        early = f" ({self.finished_early} attempt finished before its kill)" * bool(
            self.finished_early
        )
        return (
            f"{self.name}: reference {self.reference_s:.1f} s; killed at [{k}] s{early}; "
            f"{self.reruns} reruns; {self.orphans} orphans; {verdict}"
            + "".join(f"\n    {d}" for d in self.differences + self.leftovers + self.outside)
        )


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2 :].split()
            parent[int(d.name)] = int(fields[1])
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"  # a zombie has died


def _run(
    argv: list[str],
    env: dict,
    cwd: Path,
    kill_at: float | None,
    timeout: float,
    forker: Forker | None = None,
):
    """Run ``argv`` (as a new process, or forked by ``forker``); SIGKILL its top process
    ``kill_at`` s after the start. Returns (return code or None when killed, orphans,
    seconds)."""
    t0 = time.perf_counter()
    with tempfile.NamedTemporaryFile(prefix="liphys-killtest-", suffix=".err") as err:
        if forker is not None:
            proc = forker.start(argv, env, cwd, Path(err.name))
        else:
            proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        try:
            proc.wait(timeout=kill_at if kill_at is not None else timeout)
        except subprocess.TimeoutExpired:
            if kill_at is None:
                proc.kill()
                raise
        except BaseException:  # a forker must not be left in the middle of a request
            proc.kill()
            raise
        else:
            if proc.returncode != 0:
                err.seek(0)
                tail = err.read().decode(errors="replace")[-3000:]
                raise RuntimeError(f"{' '.join(argv)} exited with {proc.returncode}:\n{tail}")
            return proc.returncode, 0, time.perf_counter() - t0
        kids = _children(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    t_kill = time.time()
    while time.time() < t_kill + ORPHAN_S and any(_alive(c) for c in kids):
        time.sleep(0.01)
    orphans = [c for c in kids if _alive(c)]
    for c in orphans:  # counted, then cleaned up so the next attempt starts clean
        try:
            os.kill(c, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return None, len(orphans), time.perf_counter() - t0


def liphys_args(argv: list[str]) -> list[str]:
    """The arguments after ``liphys`` of a command line made by :func:`liphys_argv`."""
    return _module_args(argv)[1]


def _module_args(argv: list[str]) -> tuple[str, list[str]]:
    """``(MODULE, ARGS)`` of a ``python -m MODULE ARGS`` command line of this interpreter."""
    argv = list(map(str, argv))
    if len(argv) < 3 or argv[0] != sys.executable or argv[1] != "-m":
        raise ValueError(f"not a 'python -m MODULE' command line of this Python: {argv[:3]}")
    return argv[2], argv[3:]


_PRELOAD = (
    "matplotlib.pyplot",
    "mpl_toolkits.mplot3d",
    "scipy.ndimage",
    "scipy.spatial",
    "liphys.stages.learn",
    "liphys.stages.renderer",
    "liphys.stages.initial_state",
    "liphys.eval.particles",
    "liphys.transfer",
    "liphys.viz",
)
"""What a liphys command imports on its way, besides torch, and a forker imports once:
pictures (matplotlib: about 1 s a process), the first frame's and the solver's scipy
parts, the stages. Not Mitsuba, which starts threads of its own; nothing that computes."""


class Forker:
    """A Python that has imported torch, torch's compiler, a command's module and what its
    commands import on their way (``_PRELOAD``) once (7-8 s on a 2-core machine, paid by
    every ``liphys`` process that trains) and forks a fresh child for each
    ``python -m MODULE ARGS`` command line it is given.

    The child is a process of its own, killed and reaped like one: it resets what a new
    interpreter would not share with its siblings (the working folder, the environment,
    the standard streams, ``sys.argv``, Python's, NumPy's and torch's global random
    state, torch's threads), runs the module as ``python -m`` does and ends as an
    interpreter does (atexit handlers, threads joined). Its warning filters are the
    forker's, those of a new interpreter after the same imports. What it cannot reset is
    the string hash seed; :func:`kill_and_rerun` therefore forks the reference run and
    the killed attempts from two forkers started with different seeds, so an output that
    depends on set order still shows as a difference. The forker never computes: besides
    its own, its only threads are those torch and OpenBLAS start idle at import (none with
    ``OMP_NUM_THREADS=1``, as the tests run).
    """

    def __init__(self, env: dict, hash_seed: int, module: str):
        code = "import sys; from liphys.killtest import _serve; _serve(sys.argv[1])"
        self.module, self.hash_seed = module, hash_seed
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, module],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env={**env, "PYTHONHASHSEED": str(hash_seed)},
            bufsize=0,
        )
        self._buf = b""  # what has been read of its answers and not yet taken
        self._ready = False  # "ready" is read at the first start, so two start at once

    def _expect(self, word: str, timeout: float | None = None) -> str | None:
        """The forker's next answer, which must start with ``word`` (None: none came
        within ``timeout`` s). Reads the pipe itself, so that a line that came with the
        one before is not missed while waiting."""
        fd = self.proc.stdout.fileno()
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        while b"\n" not in self._buf:
            wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if not select.select([fd], [], [], wait)[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"the forker of {self.module} ended (status {self.proc.wait()})")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        text = line.decode()
        if not text.startswith(word):
            raise RuntimeError(f"the forker said {text!r}, expected {word!r}")
        return text[len(word) :].strip()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_ready(self) -> Forker:
        """Wait until the imports are done (so that they are not timed as a run)."""
        if not self._ready:
            self._expect("ready")
            self._ready = True
        return self

    def start(self, argv: list[str], env: dict, cwd: Path, stderr: Path) -> _Forked:
        module, args = _module_args(argv)
        if module != self.module:
            raise ValueError(f"this forker runs {self.module}, not {module}")
        self.wait_ready()
        req = {"args": args, "env": env, "cwd": str(cwd), "stderr": str(stderr)}
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        return _Forked(self, int(self._expect("pid ")))

    def close(self) -> None:
        with contextlib.suppress(OSError):  # BrokenPipeError: it has gone already
            self.proc.stdin.close()  # its loop ends at the end of its input
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:  # a child that hangs keeps it waiting
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


class _Forked:
    """One forked command, with the part of ``subprocess.Popen``'s interface that
    :func:`_run` uses."""

    def __init__(self, forker: Forker, pid: int):
        self.forker, self.pid, self.returncode = forker, pid, None

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            code = self.forker._expect("exit ", timeout)
            if code is None:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            self.returncode = int(code)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        # an exit already reported means the pid is reaped (and may be another's now)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.wait(timeout=0)
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)
        self.wait()


def _serve(module: str) -> None:
    """The forker's loop (see :class:`Forker`): one JSON request a line on stdin; answers
    ``pid N`` when the child is forked and ``exit CODE`` when it has ended."""
    import importlib

    import matplotlib
    import torch
    import torch._dynamo  # noqa: F401 (what a command's first optimizer imports)

    matplotlib.use("Agg")  # liphys draws only to files, with this backend
    for name in (module, *_PRELOAD):  # their imports, once; the module runs in each child
        importlib.import_module(name)
    print("ready", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            rc = 1
            try:
                rc = _child(module, req, torch)
            finally:
                raise SystemExit(rc)  # out of the loop: the interpreter's own exit
        print(f"pid {pid}", flush=True)
        _, status = os.waitpid(pid, 0)
        print(f"exit {os.waitstatus_to_exitcode(status)}", flush=True)


def _child(module: str, req: dict, torch) -> int:
    """A forked command, set up as a new interpreter would be; returns its exit status."""
    import runpy
    import traceback

    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    null = os.open(os.devnull, os.O_RDWR)
    err = os.open(req["stderr"], os.O_WRONLY | os.O_APPEND)
    for fd, to in ((0, null), (1, null), (2, err)):
        os.dup2(to, fd)
    os.close(null)
    os.close(err)
    sys.stdin = open(0, closefd=False)
    sys.stdout = open(1, "w", closefd=False)
    sys.stderr = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)
    sys.argv = [module, *req["args"]]  # argv[0] becomes the module's path, as with -m
    random.seed()
    np.random.seed()  # noqa: NPY002 (the legacy global state a new interpreter draws)
    torch.seed()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", os.cpu_count() or 1)))
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        return 0
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(e.code, file=sys.stderr)
        return 1
    except BaseException:
        traceback.print_exc()
        return 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()


_FORKERS: dict[tuple[str, str, str], Forker] = {}


def forker(role: str, env: dict, module: str) -> Forker:
    """This process's forker for ``role`` (``reference`` or ``attempt``, each with its own
    hash seed), ``module`` and the environment's thread count; started on first use,
    closed at exit."""
    import atexit

    key = (role, module, env.get("OMP_NUM_THREADS", ""))
    f = _FORKERS.get(key)
    if f is not None and not f.alive():
        f.close()
        f = None
    if f is None:
        if not _FORKERS:
            atexit.register(lambda: [x.close() for x in _FORKERS.values()])
        seed = random.SystemRandom().randrange(1, 2**32)
        f = _FORKERS[key] = Forker(env, hash_seed=seed, module=module)
    return f


def snapshot(root: Path, skip: list[Path]) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file under ``root`` outside the folders ``skip``."""
    skip = {s.resolve() for s in skip}
    out = {}
    for dirpath, dirs, files in os.walk(root):
        d = Path(dirpath).resolve()
        dirs[:] = [x for x in dirs if (d / x) not in skip]
        for f in files:
            p = d / f
            if p in skip:
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            out[str(p)] = (st.st_size, st.st_mtime_ns)
    return out


def kill_and_rerun(
    name: str,
    argv_for,
    work: Path,
    kills: int = 3,
    seed: int = 0,
    threads: int = 1,
    rtol: float = 0.0,
    timeout: float = 1800.0,
    beside: tuple[str, ...] = (),
    fork: bool = False,
) -> KillReport:
    """Run ``argv_for(out, cache)`` uninterrupted and killed ``kills`` times; compare.
    ``beside`` names outputs the command writes next to its folder, as suffixes of the
    folder's name (``generate video``: ``.particles.h5``). ``fork``: start each run as a
    fork of a :class:`Forker` instead of a new interpreter (the test suite's choice: it
    saves the 6-7 s of imports a run; the soak, ``benchmarks/kill_rerun.py``, starts new
    interpreters); the command line must then be ``python -m MODULE ...`` (:func:`liphys_argv`).

    Each run gets its own (empty) solver cache folder, so building the cache is killed
    too. Every kill comes 10-60 % of the reference's time after its attempt started; an
    attempt that finishes first ends the kills."""
    work = Path(work).resolve()
    ref, got = work / f"{name}.reference", work / f"{name}.killed"
    caches = [work / f"{name}.reference.cache", work / f"{name}.killed.cache"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    forkers = (None, None)
    if fork:
        module = _module_args(argv_for(ref, caches[0]))[0]
        forkers = (forker("reference", env, module), forker("attempt", env, module))
        forkers = tuple(f.wait_ready() for f in forkers)  # both import at once, untimed
    _, _, t_ref = _run(argv_for(ref, caches[0]), env, work, None, timeout, forkers[0])
    report = KillReport(name, t_ref)
    rng = random.Random(seed)
    own = [ref, got, *caches] + [Path(f"{o}{b}") for o in (ref, got) for b in beside]
    before = snapshot(work, own)
    finished = False
    for _ in range(kills):
        at = rng.uniform(0.1, 0.6) * t_ref
        rc, orphans, _ = _run(argv_for(got, caches[1]), env, work, at, timeout, forkers[1])
        report.orphans += orphans
        if rc is None:
            report.kills.append(at)
        else:
            report.finished_early += 1
            finished = True
            break
    if not finished:
        _run(argv_for(got, caches[1]), env, work, None, timeout, forkers[1])
    report.reruns = len(report.kills)
    after = snapshot(work, own)
    report.outside = [f"changed outside the output folder: {p}" for p in _changed(before, after)]
    report.differences = compare_trees(ref, got, rtol=rtol)
    roots = (str(ref), str(got))
    for b in beside:
        ra, ga = Path(f"{ref}{b}"), Path(f"{got}{b}")
        if ra.exists() != ga.exists():
            report.differences.append(f"{got.name}{b}: exists only on one side")
        elif ra.exists() and (d := compare_files(ra, ga, rtol, roots)):
            report.differences.append(f"{got.name}{b}: {d}")
    report.leftovers = [f"temporary file left: {p}" for p in leftovers(got)]
    return report


def _changed(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def leftovers(root: Path) -> list[str]:
    return sorted(
        str(p.relative_to(root))
        for p in Path(root).rglob("*")
        if p.is_file() and any(fnmatch.fnmatch(p.name, t) for t in TEMPORARY)
    )


def _files(root: Path) -> dict[str, Path]:
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file() and not any(fnmatch.fnmatch(p.name, g) for g in IGNORED):
            out[str(p.relative_to(root))] = p
    # Of a run's checkpoints only the newest is compared: the set kept can differ by
    # the checkpoints a resumed run wrote on the wall clock.
    cks = sorted(k for k in out if "/checkpoints/" in f"/{k}" or k.startswith("checkpoints/"))
    by_dir: dict[str, list[str]] = {}
    for k in cks:
        by_dir.setdefault(str(Path(k).parent), []).append(k)
    for ks in by_dir.values():
        for k in sorted(ks)[:-1]:
            del out[k]
    return out


def compare_trees(ref: Path, got: Path, rtol: float = 0.0) -> list[str]:
    """Differences between two output folders (empty: the same result). Each folder's
    own path, where a file records it, reads as ``<out>``."""
    a, b = _files(ref), _files(got)
    diffs = [f"only in the reference: {k}" for k in sorted(set(a) - set(b))]
    diffs += [f"only after the kills: {k}" for k in sorted(set(b) - set(a))]
    for k in sorted(set(a) & set(b)):
        d = compare_files(a[k], b[k], rtol, (str(Path(ref).resolve()), str(Path(got).resolve())))
        if d:
            diffs.append(f"{k}: {d}")
    return diffs


def compare_files(a: Path, b: Path, rtol: float = 0.0, roots=("", "")) -> str | None:
    ext = a.suffix.lower()

    def _strip(x):
        return _strip_in(x, roots)

    if ext == ".h5":
        return _cmp(_strip(_h5(a)), _strip(_h5(b)), rtol)
    if ext == ".json":
        return _cmp(_strip(json.loads(a.read_text())), _strip(json.loads(b.read_text())), rtol)
    if ext == ".csv":
        return _cmp(_strip(_csv(a)), _strip(_csv(b)), rtol)
    if ext == ".pt":
        import torch

        ka = torch.load(a, map_location="cpu", weights_only=True)
        kb = torch.load(b, map_location="cpu", weights_only=True)
        return _cmp(_strip(ka), _strip(kb), rtol)
    if ext in (".npz", ".npy"):
        za, zb = np.load(a), np.load(b)
        if ext == ".npy":
            return _cmp(za, zb, rtol)
        return _cmp({k: za[k] for k in za.files}, {k: zb[k] for k in zb.files}, rtol)
    if ext == ".png":
        import imageio.v3 as iio

        return _cmp(iio.imread(a), iio.imread(b), rtol)
    return None if a.read_bytes() == b.read_bytes() else "bytes differ"


def _csv(p: Path) -> list[dict]:
    import csv

    with open(p, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in VOLATILE_KEYS} for r in csv.DictReader(fh)]


def _strip_in(x, roots=("", "")):
    """``x`` without wall-clock keys, with the output folders' paths made the same."""
    if isinstance(x, dict):
        return {k: _strip_in(v, roots) for k, v in x.items() if k not in VOLATILE_KEYS}
    if isinstance(x, (list, tuple)):
        return [_strip_in(v, roots) for v in x]
    if isinstance(x, str):
        for r in roots:
            if r:
                x = x.replace(r, "<out>")
    return x


def _cmp(a, b, rtol: float, where: str = "") -> str | None:
    import torch

    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    if isinstance(b, torch.Tensor):
        b = b.detach().cpu().numpy()
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return f"{where or 'keys'}: keys {sorted(set(a) ^ set(b))[:5]} differ"
        for k in a:
            d = _cmp(a[k], b[k], rtol, f"{where}.{k}" if where else str(k))
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _cmp(x, y, rtol, f"{where}[{i}]")
            if d:
                return d
        return None
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype:
            return f"{where}: shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
        if a.dtype.kind in "fc":
            if rtol == 0.0:
                same = np.array_equal(a, b, equal_nan=True)
            else:
                same = np.allclose(a, b, rtol=rtol, atol=rtol, equal_nan=True)
            if not same:
                err = float(np.nanmax(np.abs(a.astype(np.float64) - b.astype(np.float64))))
                return f"{where}: differs by up to {err:.3g}"
            return None
        return None if np.array_equal(a, b) else f"{where}: values differ"
    if isinstance(a, float) and isinstance(b, float) and rtol:
        return None if abs(a - b) <= rtol * max(1.0, abs(a)) else f"{where}: {a} vs {b}"
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def _h5(path: Path) -> dict:
    """Every dataset and attribute of an HDF5 file, by name."""
    import h5py

    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            out[f"{name}@"] = {k: _attr(v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]

        out["/@"] = {k: _attr(v) for k, v in f.attrs.items()}
        f.visititems(visit)
    return out


def _attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def liphys_argv(*args: str) -> list[str]:
    """The command line of ``liphys ARGS`` run with this interpreter."""
    return [sys.executable, "-m", "liphys.cli", *map(str, args)]
