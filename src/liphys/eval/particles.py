"""Table 2: particle-space evaluation of the Stage A simulators on held-out scenes.

For each test scene:

* short term: windows of 2 given frames, starting every ``short_stride`` frames; the
  model predicts 2 frames; d_{t+1}, d_{t+2} are the one-to-one distances;
* long term: the first ``n_given`` frames given, ``rollout_steps`` predicted; d̄ is the
  mean over the predicted frames of the distance from each true particle to the
  nearest predicted one.

A probabilistic model draws ``samples`` latent sequences (prior latents); each sample
gives one value per metric (averaged over scenes) and the table shows the mean ± std
over samples, as the paper does. All figures are millimetres.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from liphys.data import ParticleFile, ParticleSequences, assemble_split, write_scene_file
from liphys.data.files import json_text, split_path, write_bytes_atomic
from liphys.errors import ConfigError, DatasetError, warn_outside
from liphys.eval.metrics import mean_nearest_distance, one_to_one_distance
from liphys.models import Simulator
from liphys.models.simulator import batched_rollout
from liphys.progress import tqdm
from liphys.scenes.containers import outside_fraction

METHOD_NAMES = {
    "constant_velocity": "Constant velocity + gravity",
    "cconv": "CConv (Ummenhofer et al.)",
    "sysid": "Sys-ID CConv (sees true ν, ρ)",
    "global_latent": "Global latent",
    "probabilistic": "Ours (probabilistic)",
    "dpinet": "DPI-Net (Li et al.)",
    "tie": "TIE (Shao et al.)",
    "dmcf": "DMCF (Prantl et al.)",
}


@dataclass
class EvalSettings:
    """How much of the test split to evaluate, and how (see the module docstring)."""

    scenes: int = 60
    samples: int = 10
    n_given: int = 10
    rollout_steps: int = 190
    short_stride: int = 10
    seed: int = 0

    @classmethod
    def for_preset(cls, sizes) -> EvalSettings:
        """A ``SimulatorPreset``'s evaluation sizes."""
        return cls(
            scenes=sizes.eval_scenes,
            samples=sizes.eval_samples,
            n_given=sizes.n_given,
            rollout_steps=sizes.rollout_steps,
            short_stride=sizes.short_stride,
        )


@dataclass
class MethodResult:
    """One row of the table: per-sample values (mm) and per-scene details."""

    name: str
    kind: str
    source: str
    d1: list[float] = field(default_factory=list)
    d2: list[float] = field(default_factory=list)
    dbar: list[float] = field(default_factory=list)
    one: list[float] = field(default_factory=list)
    """Per sample: the one-to-one error d_t averaged over the long rollout's frames, mm."""
    per_scene: list[dict] = field(default_factory=list)
    ms_per_frame: float = float("nan")
    escaped: list[float] = field(default_factory=list)
    """Per sample: percent of predicted particles outside the container at the last frame."""

    def summary(self) -> dict:
        def ms(v):
            a = np.asarray(v, dtype=np.float64)
            if not len(a):
                return float("nan"), 0.0
            return float(a.mean()), float(a.std()) if len(a) > 1 else 0.0

        out = {"method": self.name, "kind": self.kind, "source": self.source}
        for key in ("d1", "d2", "dbar", "one"):
            out[f"{key}_mm"], out[f"{key}_std_mm"] = ms(getattr(self, key))
        out["samples"] = len(self.dbar)
        out["escaped_pct"], _ = ms(self.escaped) if self.escaped else (float("nan"), 0.0)
        out["rollout_ms_per_frame"] = self.ms_per_frame
        return out


def escaped_fraction(pos: torch.Tensor, seq: dict) -> float:
    """Fraction of particles ``[N, 3]`` more than one particle radius outside the
    container's boundary particles' bounding box (fluid that leaked through a wall)."""
    return outside_fraction(pos, seq["box"], float(seq["particle_radius"]))


def _scene_item(seq: dict, start: int, length: int) -> dict:
    return {
        **seq,
        "pos": seq["pos"][start : start + length],
        "vel": seq["vel"][start : start + length],
    }


def check_compatible(model: Simulator, seq: dict, source: str) -> None:
    r, mr = float(seq["particle_radius"]), model.config.particle_radius
    if not model.config.fits_radius(r):
        raise DatasetError(
            f"{source} was trained for particle radius {mr:g} m, but scene {seq['scene']} has "
            f"{r:g} m; evaluate on data of the model's radius{_shipped_hint(r)}"
        )


def _shipped_hint(r: float) -> str:
    from liphys.store.registry import shipped_models

    names = [n for n, e in shipped_models().items() if abs(e.particle_radius - r) <= 1e-6 * r]
    return f", or use a shipped model built for {r:g} m: {', '.join(names)}" if names else ""


def _evaluate_scene(model, seq, si, s: EvalSettings, n_samples, sample, clamp, source) -> dict:
    """One scene's errors (one value per sample), its per-scene row, and its first
    sample's long rollout. Its latent samples come from a generator seeded by the scene's
    index, so a scene gives the same numbers whichever process evaluates it."""
    check_compatible(model, seq, source)
    T = int(seq["pos"].shape[0])
    if T < s.n_given + 1 or T < 4:
        raise DatasetError(f"scene {seq['scene']} has {T} frames, too few to evaluate")
    steps = min(s.rollout_steps, T - s.n_given)
    gen = torch.Generator(model.device).manual_seed(s.seed * 100_003 + si)
    starts = list(range(0, T - 3, s.short_stride))
    wins = [_scene_item(seq, a, 4) for a in starts for _ in range(n_samples)]
    preds = batched_rollout(model, wins, 2, 2, sample, gen)
    e1 = np.zeros((n_samples, len(starts)))
    e2 = np.zeros_like(e1)
    for w, pred in enumerate(preds):
        k, i = divmod(w, n_samples)
        a = starts[k]
        e1[i, k] = one_to_one_distance(pred[2], seq["pos"][a + 2])
        e2[i, k] = one_to_one_distance(pred[3], seq["pos"][a + 3])
    t0 = time.perf_counter()
    longs = batched_rollout(model, [seq] * n_samples, s.n_given, steps, sample, gen, clamp)
    seconds = time.perf_counter() - t0
    true = seq["pos"][s.n_given : s.n_given + steps]
    dbs = np.array([mean_nearest_distance(p[s.n_given :], true) for p in longs])
    ones = np.array(
        [torch.linalg.vector_norm(p[s.n_given :].double() - true.double(), dim=-1).mean()
         for p in longs]
    )  # fmt: skip
    esc = np.array([escaped_fraction(p[-1], seq) for p in longs])
    return {
        "cols": {"d1": e1.mean(1), "d2": e2.mean(1), "db": dbs, "one": ones, "es": esc},
        "row": {
            "scene": seq["scene"],
            "particles": int(seq["pos"].shape[1]),
            "d1_mm": 1000 * float(e1.mean()),
            "d2_mm": 1000 * float(e2.mean()),
            "dbar_mm": 1000 * float(dbs.mean()),
            "dbar_std_mm": 1000 * float(dbs.std()),
            "one_mm": 1000 * float(ones.mean()),
            "escaped_pct": 100 * float(esc.mean()),
        },
        "rollout": longs[0].numpy(),
        "seconds": seconds,
        "frames": steps * n_samples,
    }


_WORKER: dict = {}


def _init_eval_worker(model, data, args) -> None:
    torch.set_num_threads(1)
    _WORKER.update(model=model, data=data, args=args)


def _eval_in_worker(si: int) -> dict:
    w = _WORKER
    return _evaluate_scene(w["model"], w["data"][si], si, *w["args"])


def _scene_results(model, data, n_scenes, args, workers: int):
    """Each scene's result, in scene order; ``workers`` processes share the scenes."""
    if workers <= 1 or n_scenes <= 1:
        for si in range(n_scenes):
            yield _evaluate_scene(model, data[si], si, *args)
        return
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    from liphys.procs import pool_initializer

    target = "liphys.eval.particles:_init_eval_worker"
    with ProcessPoolExecutor(
        min(workers, n_scenes),
        mp.get_context("spawn"),
        initializer=pool_initializer,
        initargs=(os.getpid(), target, model.cpu(), data, args),
    ) as ex:
        yield from ex.map(_eval_in_worker, range(n_scenes))


def evaluate_method(
    model: Simulator,
    data: ParticleSequences,
    settings: EvalSettings,
    name: str,
    source: str,
    keep_rollouts: int = 0,
    progress: bool = True,
    sample: bool = True,
    clamp: bool = False,
    workers: int = 1,
) -> tuple[MethodResult, dict[str, np.ndarray]]:
    """Evaluate one model; returns its row and the first sample's rollouts of the first
    ``keep_rollouts`` scenes (name -> positions [T, N, 3]). ``sample=False`` runs a
    probabilistic model once on its latent means instead of drawing samples; ``clamp``
    keeps the long rollouts inside the container (see ``Simulator.rollout``).
    ``workers`` > 1 spreads the scenes over that many processes (one thread each, CPU
    models); the numbers are those of one process (bitwise when it runs one thread)."""
    s = settings
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    n_samples = s.samples if model.probabilistic and sample else 1
    res = MethodResult(name, model.config.kind, source)
    kept: dict[str, np.ndarray] = {}
    # Per scene, one value per sample: d_{t+1}, d_{t+2}, d̄ and the escaped fraction.
    cols: dict[str, list[np.ndarray]] = {"d1": [], "d2": [], "db": [], "one": [], "es": []}
    n_scenes = min(s.scenes, len(data))
    if model.device.type != "cpu":
        workers = 1
    rollout_time = rollout_frames = 0
    bar = tqdm(total=n_scenes, desc=f"evaluate {name}", unit="scene", disable=not progress)
    args = (s, n_samples, sample, clamp, source)
    for si, r in enumerate(_scene_results(model, data, n_scenes, args, workers)):
        for key, v in r["cols"].items():
            cols[key].append(v)
        res.per_scene.append(r["row"])
        rollout_time += r["seconds"]
        rollout_frames += r["frames"]
        if si < keep_rollouts:
            kept[r["row"]["scene"]] = r["rollout"]
        bar.update(1)
        bar.set_postfix(dbar_mm=f"{1000 * np.mean(cols['db']):.1f}")
    bar.close()
    d1, d2, db, one, es = (np.stack(cols[k], 1) for k in ("d1", "d2", "db", "one", "es"))
    res.d1 = (1000 * d1.mean(1)).tolist()
    res.d2 = (1000 * d2.mean(1)).tolist()
    res.dbar = (1000 * db.mean(1)).tolist()
    res.one = (1000 * one.mean(1)).tolist()
    res.escaped = (100 * es.mean(1)).tolist()
    per_scene = es.mean(0)  # es: [samples, scenes]
    worst = int(np.argmax(per_scene))
    warn_outside(float(per_scene[worst]), f"{name} on scene {res.per_scene[worst]['scene']}")
    res.ms_per_frame = 1000 * rollout_time / max(rollout_frames, 1)
    return res, kept


def _pm(mean: float, std: float, samples: int) -> str:
    return f"{mean:.2f} ± {std:.2f}" if samples > 1 else f"{mean:.2f}"


def table_markdown(rows: list[dict]) -> str:
    lines = [
        "| Method | d_{t+1} (mm) | d_{t+2} (mm) | d̄ (mm) | one-to-one (mm) | samples "
        "| escaped (%) | rollout ms/frame |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        n = r["samples"]
        lines.append(
            f"| {r['method']} | {_pm(r['d1_mm'], r['d1_std_mm'], n)} | "
            f"{_pm(r['d2_mm'], r['d2_std_mm'], n)} | {_pm(r['dbar_mm'], r['dbar_std_mm'], n)} "
            f"| {_pm(r['one_mm'], r['one_std_mm'], n)} | {n} | {r['escaped_pct']:.1f} "
            f"| {r['rollout_ms_per_frame']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def write_rollouts(path: Path, truth_file: Path, rollouts: dict[str, np.ndarray], method: str):
    """Rollouts as a particle split file (split ``rollout``) that ``liphys show`` reads:
    each scene's record from the test split with the predicted positions."""
    path = Path(path)
    parts = path.parent / f".{path.stem}.parts"
    parts.mkdir(parents=True, exist_ok=True)
    files = []
    with ParticleFile(truth_file) as pf:
        for i, (name, pos) in enumerate(rollouts.items()):
            rec = pf.read(name)
            rec.positions = pos.astype(np.float32)
            vel = np.zeros_like(rec.positions)
            dt = float(rec.attrs["dt"])
            vel[1:] = (rec.positions[1:] - rec.positions[:-1]) / dt
            vel[0] = rec.velocities[0]
            rec.velocities = vel
            rec.frame_times = rec.frame_times[: len(pos)]
            rec.attrs = {**rec.attrs, "method": method, "n_frames": len(pos)}
            f = parts / f"{i:05d}.h5"
            write_scene_file(f, "rollout", rec)
            files.append(f)
    assemble_split(files, path, "rollout")
    for f in files:
        f.unlink()
    parts.rmdir()
    return path


def _picture(rollouts: list[Path], split: Path, out: Path) -> Path:
    """``rollouts.png``: each kept scene's truth, with every method's rollout of it
    below (one row each, in the table's order)."""
    from liphys.viz import load_scenes, show_comparison

    preds = [rec for path in rollouts for rec in load_scenes(path, limit=1000)]
    truth = load_scenes(split, scenes=[p.name for p in preds])
    return show_comparison(truth, preds, out)


def write_table(out: Path, rows: list[dict], results: list[MethodResult], settings: EvalSettings):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = table_markdown(rows)
    write_bytes_atomic(out / "table2.md", md.encode())
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(out / "table2.csv", fh.getvalue().encode())
    detail = {
        "settings": settings.__dict__,
        "methods": [
            {
                **r.summary(),
                "per_sample": {"d1_mm": r.d1, "d2_mm": r.d2, "dbar_mm": r.dbar, "one_mm": r.one},
                "per_scene": r.per_scene,
            }
            for r in results
        ],
    }
    write_bytes_atomic(out / "table2.json", json_text(detail).encode())
    return md


def evaluate_particles(
    methods: list[tuple],
    data: Path,
    settings: EvalSettings,
    out: Path | None = None,
    keep_rollouts: int = 2,
    progress: bool = True,
    workers: int = 1,
) -> tuple[list[dict], str]:
    """Evaluate ``(name, source, model, sample[, clamp])`` on the test split of ``data``;
    writes ``table2.md``, ``table2.csv``, ``table2.json``, ``rollouts/*.h5`` (the first
    ``keep_rollouts`` scenes of each method) and ``rollouts.png`` (those scenes' truth
    with every method's rollout below) under ``out``.
    Returns the rows and the Markdown table."""
    if not methods:
        raise ConfigError("nothing to evaluate: give at least one run")
    split = split_path(data, "test")
    seqs = ParticleSequences(split)
    results, rows, stems, saved = [], [], set(), []
    for name, source, model, sample, *rest in methods:
        clamp = bool(rest and rest[0])
        res, kept = evaluate_method(
            model, seqs, settings, name, source, keep_rollouts, progress, sample, clamp, workers
        )
        results.append(res)
        rows.append(res.summary())
        if out is not None and kept:
            base = model.config.kind + ("" if sample else "_means") + ("_clamped" if clamp else "")
            stem, i = base, 1
            while stem in stems:
                i += 1
                stem = f"{base}_{i}"
            stems.add(stem)
            saved.append(write_rollouts(Path(out) / "rollouts" / f"{stem}.h5", split, kept, name))
    md = table_markdown(rows) if out is None else write_table(out, rows, results, settings)
    if saved:  # after the tables: a picture that fails loses no figures
        _picture(saved, split, Path(out) / "rollouts.png")
    return rows, md


def method_label(meta: dict) -> str:
    """A model's row label: a shipped model's own, else its kind's (``METHOD_NAMES``)."""
    label = METHOD_NAMES.get(meta["model_kind"], meta["model_kind"])
    if meta.get("shipped"):
        from liphys.store.registry import get_shipped

        label = get_shipped(meta["shipped"]).info.get("label", label)
    return label


def evaluate_runs(
    runs: list[Path],
    data: Path | None = None,
    preset: str | None = None,
    out: Path | None = None,
    constant_velocity: bool = True,
    latent_means: bool = False,
    clamped: bool = False,
    device: str = "cpu",
    keep_rollouts: int = 2,
    progress: bool = True,
    workers: int = 1,
    **overrides,
) -> tuple[list[dict], str]:
    """Table 2 for trained runs (their newest checkpoints) plus, by default, the
    constant-velocity baseline; ``latent_means`` adds a row per latent model run on its
    latent means instead of samples, ``clamped`` a row per learned model whose long
    rollouts are kept inside the container. ``data`` defaults to the first run's dataset folder and
    the sizes to its preset; ``overrides`` (``scenes``, ``samples``, ...) change them."""
    from liphys.models import SimulatorConfig, build_simulator
    from liphys.presets import get_simulator_preset
    from liphys.stages import load_simulator

    methods = []
    first_cfg = None
    loaded = [(run, *load_simulator(run, device)) for run in runs]
    labels = [method_label(meta) for _, _, meta in loaded]
    for (run, model, meta), label in zip(loaded, labels, strict=True):
        tc = meta.get("train_config", {})
        first_cfg = first_cfg or tc
        if labels.count(label) > 1:  # two runs of one kind: tell their rows apart
            label = f"{label} ({run})"
        src = f"{run} (step {meta['step']})"
        methods.append((label, src, model, True))
        if latent_means and model.probabilistic:
            methods.append((f"{label} on latent means", src, model, False))
        if clamped:
            methods.append((f"{label} with clamping", src, model, True, True))
    if data is None:
        if not first_cfg:
            raise ConfigError("give --data: there is no run to take the dataset from")
        data = Path(first_cfg["data"][0]).parent
    name = preset or (first_cfg or {}).get("preset", "small")
    settings = EvalSettings.for_preset(get_simulator_preset(name))
    for k, v in overrides.items():
        if v is not None:
            if not hasattr(settings, k):
                raise ConfigError(f"unknown evaluation setting {k!r}")
            if k in ("scenes", "samples", "rollout_steps", "n_given", "short_stride") and v < 1:
                raise ConfigError(f"{k} must be at least 1, got {v}")
            setattr(settings, k, v)
    if constant_velocity:
        with ParticleFile(split_path(data, "test")) as pf:
            attrs = pf.attrs(pf.scenes[0])
        cfg = SimulatorConfig(
            kind="constant_velocity", particle_radius=attrs["particle_radius"], dt=attrs["dt"]
        )
        methods.insert(
            0,
            (
                METHOD_NAMES["constant_velocity"],
                "no training",
                build_simulator(cfg).to(device),
                True,
            ),
        )
    return evaluate_particles(methods, data, settings, out, keep_rollouts, progress, workers)
