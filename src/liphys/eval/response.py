"""The response yardstick (issue 24): does a simulator's own error stay well under what
viscosity does, and does its rollout move with viscosity as the solver's does?

It reads a response set (``liphys generate response``): every start simulated at each
viscosity of ``RESPONSE_VISCOSITIES`` (split ``nu<ν>``) and once more at each from a start
moved by 0.5 mm (split ``shifted_nu<ν>``). Every number is a one-to-one distance (particle i against
particle i, the same particles in every split), averaged over particles and over the
predicted frames, in mm:

* ``error``: the model's rollout from each scene's first ``n_given`` frames against that
  scene (a Sys-ID model is given the scene's true viscosity), per start and viscosity;
* ``spread_neighbour`` / ``spread_extreme``: the truth at one viscosity against the truth
  at the next one up, and at the lowest against the highest; the error's ratio to them
  says whether the model can tell neighbouring (or any) viscosities apart;
* ``response``: the model's rollout at the lowest viscosity against its rollout at the
  highest, over the truth's ``spread_extreme`` (1: it responds as the solver does);
* ``floor``: the truth at each viscosity against its rerun from the moved start, what no
  simulator can beat (it depends on ν: a thin fluid splashes, and a splash amplifies a
  0.5 mm change into centimetres);
* ``free_fall``: before a body first comes within 4 particle radii of a wall (the
  solver's kernel support, where the walls begin to act on it), the
  centre-of-mass error and the shape error (particles about their centre of mass) at
  the last free frame (frame 17 or earlier), where the truth is ballistic.

``identify_viscosity`` fits a Sys-ID model's viscosity to perfect particles by the same
one-to-one error (the identification figures).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from liphys.data import ParticleSequences
from liphys.errors import ConfigError, DatasetError
from liphys.generate.recipes import RESPONSE_VISCOSITIES, response_split, shifted_split
from liphys.models.simulator import batched_rollout
from liphys.stages.identify import (
    SHOOTING_HORIZON,
    check_horizon,
    identify_viscosity,
    per_frame_one_to_one,
    rollout_item,
)

FREE_FALL_FRAME = 17
"""The frame at which the free-flight errors are read (the issue's), when still free."""
CONTACT_GAP = 4.0
"""A body touches the container once a particle comes this many radii near a wall: the
solver's kernel support, from which on its boundary takes part in the density."""


def load_response_set(data: Path) -> dict[str, list[dict]]:
    """Split name -> scenes (``ParticleSequences`` items) of a response-set folder."""
    data = Path(data)
    if not data.is_dir():
        raise DatasetError(
            f"{data}: no such folder; make a response set with liphys generate response "
            f"--out {data}"
        )
    out = {}
    old = (data / "shifted.h5").exists() and not any(data.glob("shifted_nu*.h5"))
    for split in [f(nu) for f in (response_split, shifted_split) for nu in RESPONSE_VISCOSITIES]:
        path = data / f"{split}.h5"
        if not path.exists() and old:
            raise DatasetError(
                f"{data} is a response set of an older liphys, with a floor at one viscosity "
                f"only; generate it again into an empty folder (liphys generate response "
                f"--out NEW) to have the floor at every viscosity"
            )
        if not path.exists():
            raise DatasetError(
                f"{data} has no {split}.h5: it is not a complete response set; run liphys "
                f"generate response --out {data} again to finish it"
            )
        seqs = ParticleSequences(path)
        out[split] = [seqs[i] for i in range(len(seqs))]
    names = [[s["scene"] for s in v] for v in out.values()]
    if any(n != names[0] for n in names):
        raise DatasetError(f"{data}: the splits do not hold the same starts")
    return out


def _check(model, seq, n_given):
    cfg = model.config
    if not cfg.fits_radius(float(seq["particle_radius"])):
        raise ConfigError(
            f"the response set's particle radius is {float(seq['particle_radius']):g} m, the "
            f"model's {cfg.particle_radius:g} m; generate the set with --radius "
            f"{cfg.particle_radius:g}"
        )
    T = int(seq["pos"].shape[0])
    if T < n_given + 2:
        raise DatasetError(f"scene {seq['scene']}: {T} frames, too few for {n_given} given")


def first_contact(seq: dict, gap: float = CONTACT_GAP) -> int:
    """The first frame at which a particle is within ``gap`` radii of the container's
    bounding box (the frame count when it never is)."""
    lo = seq["box"].min(0).values
    hi = seq["box"].max(0).values
    near = float(seq["particle_radius"]) * gap
    d = torch.minimum(seq["pos"] - lo, hi - seq["pos"]).amin(dim=(1, 2))
    hits = torch.nonzero(d < near)
    return int(hits[0]) if len(hits) else int(seq["pos"].shape[0])


def free_fall_errors(pred: torch.Tensor, true: torch.Tensor, frame: int) -> tuple[float, float]:
    """Centre-of-mass and centred-shape error at ``frame``, m."""
    p, t = pred[frame].double(), true[frame].double()
    pc, tc = p.mean(0), t.mean(0)
    com = float(torch.linalg.vector_norm(pc - tc))
    shape = float(torch.linalg.vector_norm((p - pc) - (t - tc), dim=-1).mean())
    return com, shape


def evaluate_response(
    models, data: Path, n_given: int = 2, identify: bool = False, progress: bool = True,
    identify_by: tuple[str, ...] = ("particles",), identify_starts: int | None = None,
    identify_horizon: int = 10,
) -> dict:  # fmt: skip
    """The yardstick for ``models`` (``(name, Simulator)`` pairs) on a response set;
    ``identify`` adds each Sys-ID model's ``identification_report``, by each of
    ``identify_by`` (``particles``, ``silhouette``), on the first ``identify_starts``
    starts (default all); ``identify_horizon`` H fits by particles in pieces of H frames
    from the truth (``identify_viscosity``'s multiple shooting, as ``learn PARTICLES
    --method sysid`` does by default; 0: one rollout from the first frame)."""
    identify_horizon = check_horizon(identify_horizon)  # before any rollout
    sets = load_response_set(data)
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]
    starts = [s["scene"] for s in sets[splits[0]]]
    truth = {sp: [s["pos"] for s in sets[sp]] for sp in splits}
    frames = int(truth[splits[0]][0].shape[0])
    sl = slice(n_given, frames)

    def d(a, b):
        return float(per_frame_one_to_one(a[sl], b[sl]).mean())

    spreads_nb = [
        [d(truth[a][i], truth[b][i]) for a, b in zip(splits, splits[1:], strict=False)]
        for i in range(len(starts))
    ]
    spread_ext = [d(truth[splits[0]][i], truth[splits[-1]][i]) for i in range(len(starts))]
    moved = [shifted_split(nu) for nu in RESPONSE_VISCOSITIES]
    floor = [
        [d(truth[sp][i], sets[mv][i]["pos"]) for sp, mv in zip(splits, moved, strict=True)]
        for i in range(len(starts))
    ]
    contact = [first_contact(s) for s in sets[splits[0]]]
    nb_curve = np.mean(
        [per_frame_one_to_one(truth[a][i], truth[b][i]) for a, b in zip(splits, splits[1:],
         strict=False) for i in range(len(starts))], axis=0,
    )  # fmt: skip
    floor_curve = np.mean(
        [per_frame_one_to_one(truth[sp][i], sets[mv][i]["pos"])
         for sp, mv in zip(splits, moved, strict=True) for i in range(len(starts))], axis=0,
    )  # fmt: skip
    report = {
        "data": str(data),
        "n_given": n_given,
        "frames": frames,
        "viscosities": list(RESPONSE_VISCOSITIES),
        "starts": starts,
        "truth": {
            "spread_neighbour_mm": [[1000 * x for x in row] for row in spreads_nb],
            "spread_extreme_mm": [1000 * x for x in spread_ext],
            "floor_mm": [[1000 * x for x in row] for row in floor],
            "first_contact_frame": contact,
            "spread_neighbour_curve_mm": [1000 * float(x) for x in nb_curve],
            "floor_curve_mm": [1000 * float(x) for x in floor_curve],
        },
        "models": {},
    }
    n = len(starts)
    pinned = [m for _, m in models if getattr(m, "reads_viscosity", False)]
    total = (len(models) + len(pinned)) * len(splits) * n
    bar = tqdm(total=total, desc="response", unit="scene", disable=not progress)

    def entry(pred):
        err = [[d(pred[sp][i], truth[sp][i]) for sp in splits] for i in range(n)]
        curves = np.mean(
            [per_frame_one_to_one(pred[sp][i], truth[sp][i]) for sp in splits
             for i in range(n)], axis=0,
        )  # fmt: skip
        ff = []
        for i in range(n):
            f = min(FREE_FALL_FRAME, contact[i] - 1)
            if f <= n_given:
                ff.append(None)
                continue
            rows = [free_fall_errors(pred[sp][i], truth[sp][i], f) for sp in splits]
            ff.append({"frame": f, "com_mm": 1000 * max(r[0] for r in rows),
                       "shape_mm": 1000 * max(r[1] for r in rows)})  # fmt: skip
        return {
            "error_mm": [[1000 * x for x in row] for row in err],
            "error_curve_mm": [1000 * float(x) for x in curves],
            "response_mm": [1000 * d(pred[splits[0]][i], pred[splits[-1]][i]) for i in range(n)],
            "free_fall": ff,
        }

    try:
        for name, model in models:
            for s in sets[splits[0]]:
                _check(model, s, n_given)
            items = [rollout_item(s) for sp in splits for s in sets[sp]]
            preds = batched_rollout(model, items, n_given, frames - n_given, False, progress=bar)
            pred = {sp: preds[j * n : (j + 1) * n] for j, sp in enumerate(splits)}
            report["models"][name] = entry(pred)
            if not getattr(model, "reads_viscosity", False):
                continue
            # The latent moved until the fluid reads each scene's true ν: how far the
            # latent reaches (the response) and what it buys at the true ν.
            given = {}
            for j, (nu, sp) in enumerate(zip(RESPONSE_VISCOSITIES, splits, strict=True)):
                with model.pinned_viscosity(nu):
                    given[sp] = batched_rollout(
                        model, items[j * n : (j + 1) * n], n_given, frames - n_given, False,
                        progress=bar,
                    )  # fmt: skip
            pinned_entry = entry(given)
            report["models"][name]["response_mm"] = pinned_entry["response_mm"]
            report["models"][name]["response_from"] = "latent dimension 0 pinned at each end"
            report["models"][f"{name} (latent ν pinned to the truth)"] = pinned_entry
    finally:
        bar.close()
    if identify:
        for name, model in models:
            if model.config.kind != "sysid":
                continue
            for by in identify_by:
                key = "identification" if by == "particles" else f"identification_{by}"
                report["models"][name][key] = identification_report(
                    model, sets, progress=progress, by=by, starts=identify_starts,
                    horizon=identify_horizon,  # silhouettes stay one rollout there
                )  # fmt: skip
    report["summary"] = summarise(report)
    return report


def _ratio(a, b) -> np.ndarray:
    """``a / b`` where ``b`` is above 1 µm (in mm), NaN elsewhere (a spread of zero)."""
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    out = np.full(a.shape, np.nan)
    np.divide(a, b, out=out, where=b > 1e-3)
    return out


def _ratio_stats(x):
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"mean": None, "min": None, "max": None}
    return {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}


def summarise(report: dict) -> dict:
    """Per model: the error at the true ν over the truth's neighbouring and extreme
    spreads, the response ratio, the free-fall maxima; and the truth's floor."""
    t = report["truth"]
    nb = np.asarray(t["spread_neighbour_mm"])  # [starts, levels - 1]
    # a level's neighbouring spread: the mean of the spreads to its neighbours
    levels = nb.shape[1] + 1
    per_level = np.stack(
        [nb[:, max(j - 1, 0) : j + 1].mean(1) if 0 < j < levels - 1
         else nb[:, 0 if j == 0 else -1] for j in range(levels)], 1,
    )  # fmt: skip
    ext = np.asarray(t["spread_extreme_mm"])
    floor = np.asarray(t["floor_mm"], float)  # [starts, levels]
    if floor.ndim != 2:
        raise DatasetError(
            "this response report has one floor per start (an older liphys): evaluate "
            "again on a response set made now to have the floor at every viscosity"
        )
    out = {
        "truth": {
            "spread_neighbour_mm": float(nb.mean()),
            "spread_extreme_mm": float(ext.mean()),
            "floor_mm": float(floor.mean()),
            "floor_over_neighbour": _ratio_stats(np.nanmean(_ratio(floor, per_level), 1))["mean"],
            "spread_neighbour_per_level_mm": per_level.mean(0).tolist(),
            "floor_per_level_mm": floor.mean(0).tolist(),
        },
        "models": {},
    }
    for name, m in report["models"].items():
        err = np.asarray(m["error_mm"])
        ff = [x for x in m["free_fall"] if x is not None]
        out["models"][name] = {
            "error_mm": float(err.mean()),
            "error_per_level_mm": err.mean(0).tolist(),
            "error_over_neighbour": _ratio_stats(np.nanmean(_ratio(err, per_level), 1)),
            "error_over_extreme": _ratio_stats(_ratio(err.mean(1), ext)),
            "response_ratio": _ratio_stats(_ratio(m["response_mm"], ext)),
            "free_fall_com_mm": max((x["com_mm"] for x in ff), default=None),
            "free_fall_shape_mm": max((x["shape_mm"] for x in ff), default=None),
            "free_starts": len(ff),
        }
    return out


def response_markdown(report: dict) -> str:
    """The summary as a Markdown table."""
    s = report["summary"]
    t = s["truth"]

    def f(x, digits=2):
        return "-" if x is None else f"{x:.{digits}f}"

    lines = [
        f"Response set {report['data']}: {len(report['starts'])} starts x "
        f"{len(report['viscosities'])} viscosities, one-to-one error over frames "
        f"{report['n_given']}-{report['frames'] - 1} ({report['n_given']} given).",
        "",
        f"Truth: neighbouring-ν spread {t['spread_neighbour_mm']:.1f} mm, ν "
        f"{report['viscosities'][0]:g} vs {report['viscosities'][-1]:g} spread "
        f"{t['spread_extreme_mm']:.1f} mm; floor (rerun from a start moved 0.5 mm) "
        f"{t['floor_mm']:.1f} mm ({f(t['floor_over_neighbour'])}x the neighbouring spread), "
        "per ν in the second table.",
        "",
        "| model | error at true ν (mm) | / neighbouring spread (min-max) | / extreme spread "
        "| response ratio (min-max) | free fall: CoM / shape (mm, worst start) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, m in s["models"].items():
        nb, ex, rr = m["error_over_neighbour"], m["error_over_extreme"], m["response_ratio"]
        lines.append(
            f"| {name} | {m['error_mm']:.1f} | {f(nb['mean'])} ({f(nb['min'])}-{f(nb['max'])}) "
            f"| {f(ex['mean'])} | {f(rr['mean'])} ({f(rr['min'])}-{f(rr['max'])}) | "
            f"{f(m['free_fall_com_mm'], 1)} / {f(m['free_fall_shape_mm'], 1)} "
            f"({m['free_starts']} starts) |"
        )
    levels = report["viscosities"]

    def row(label, values):
        return f"| {label} | " + " | ".join(f"{x:.1f}" for x in values) + " |"

    lines += [
        "",
        "| per ν (mm) | " + " | ".join(f"{nu:g}" for nu in levels) + " |",
        "|---|" + "---:|" * len(levels),
        row("truth: neighbouring spread", t["spread_neighbour_per_level_mm"]),
        row("truth: floor (start moved 0.5 mm)", t["floor_per_level_mm"]),
    ]
    lines += [row(f"{name}: error", m["error_per_level_mm"]) for name, m in s["models"].items()]
    if any(k.startswith("identification") for m in report["models"].values() for k in m):
        lines += [
            "",
            "| model | ν identified from perfect particles: within 1.3x | Spearman per start "
            "(min / mean) |",
            "|---|---:|---:|",
        ]
        for name, m in report["models"].items():
            for key in sorted(k for k in m if k.startswith("identification")):
                idn = m[key]
                by = "" if key == "identification" else f" (by {idn['by']})"
                if idn.get("horizon"):
                    by += f" (pieces of {idn['horizon']} frames)"
                lines.append(
                    f"| {name}{by} | {100 * idn['within_1.3x']:.0f} % | "
                    f"{idn['spearman_min']:.2f} / {idn['spearman_mean']:.2f} |"
                )
    return "\n".join(lines) + "\n"


TIE_LOG10 = 0.001
"""Readings whose log10 differ by at most this (0.23 %), one after the other in order,
tie in ``spearman``."""


def tied_ranks(x) -> np.ndarray:
    """Ranks from 1 (average ranks for ties) of ``x``, where neighbours in sorted order
    whose log10 differ by at most ``TIE_LOG10`` tie (a chain of such neighbours is one
    tie); with a value ≤ 0 only equal values tie."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="stable")
    key = np.log10(x[order]) if (x > 0).all() else x[order]
    gap = TIE_LOG10 if (x > 0).all() else 0.0
    ranks = np.empty(len(x))
    start = 0
    for i in range(1, len(x) + 1):
        if i == len(x) or not key[i] - key[i - 1] <= gap:
            ranks[order[start:i]] = (start + i + 1) / 2  # the average of ranks start+1..i
            start = i
    return ranks


def spearman(a, b) -> float:
    """Spearman's rank correlation, with neighbouring values within 0.23 % of each other
    tied (``tied_ranks``): a reading that is constant but for float noise has no order,
    not a random one. NaN where either side has a single rank (nothing ranks)."""
    ra, rb = tied_ranks(a), tied_ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return round(float(np.corrcoef(ra, rb)[0, 1]), 12)  # one swap of five is 0.9, not 0.8999...


def _unranked(rho) -> bool:
    return rho is not None and math.isnan(rho)


def _ranked(rho: float) -> float:
    """A per-start Spearman for the minimum and the mean: no order (NaN) counts as 0."""
    return 0.0 if math.isnan(rho) else rho


SILHOUETTE_VIEWS = (5, 48, 2)
"""Cameras, image size (pixels) and frame stride of ``silhouette_error``."""


def silhouette_error(
    seqs: list[dict], n_given: int, views: tuple[int, int, int] = SILHOUETTE_VIEWS
):
    """An ``error(pred, i)`` for ``identify_viscosity``: the mean squared difference
    between the Gaussian-splat silhouettes (``models.splat``) of a rollout of scene ``i``
    and of its true particles, in ``views[0]`` cameras of ``views[1]``² pixels around the
    container, every ``views[2]``-th frame after the given ones: what a perfect mask of
    a video would show (no renderer, no first-frame error)."""
    from liphys.models.splat import TRUNCATE, silhouettes
    from liphys.presets import get_visual_preset
    from liphys.render.video import rig_for

    n_views, size, stride = views
    rig = get_visual_preset("small", n_views=n_views, width=size, height=size)
    setups, targets = [], []
    for s in seqs:
        box = s["box"].double().numpy()
        cams, intr = rig_for((box.min(0), box.max(0)), rig, seed=0)  # a video's cameras
        radius = float(s["particle_radius"])
        frames = list(range(n_given, int(s["pos"].shape[0]), stride))
        setups.append((cams, intr, radius, frames))
        targets.append(
            torch.stack(
                [
                    silhouettes(s["pos"][t].double(), cams, intr, radius, truncate=TRUNCATE)
                    for t in frames
                ]
            )  # fmt: skip
        )

    def error(pred, i):
        cams, intr, radius, frames = setups[i]
        got = torch.stack([silhouettes(pred[t].double(), cams, intr, radius, truncate=TRUNCATE)
                           for t in frames])  # fmt: skip
        return float(((got - targets[i]) ** 2).mean())

    return error


def identification_report(
    model, sets: dict, n_given: int = 1, progress: bool = True, by: str = "particles",
    starts: int | None = None, horizon: int | None = SHOOTING_HORIZON,
) -> dict:  # fmt: skip
    """``identify_viscosity`` on every (start, ν) of a response set (``load_response_set``),
    from each scene's first frame as ``liphys learn PARTICLES --method sysid`` fits it: the
    fitted values, the share within a factor 1.3 of the truth and the Spearman rank
    correlation per start. ``by``: ``particles`` (the one-to-one error, in pieces of
    ``horizon`` frames from the truth; 0 or None: one rollout) or ``silhouette``
    (``silhouette_error``: perfect masks, one rollout); ``starts``: the first that many
    starts only."""
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]
    n = len(sets[splits[0]]) if starts is None else min(starts, len(sets[splits[0]]))
    seqs = [s for sp in splits for s in sets[sp][:n]]
    if by not in ("particles", "silhouette"):
        raise ConfigError(f"identification by {by!r}: choose particles or silhouette")
    error = silhouette_error(seqs, n_given) if by == "silhouette" else None
    with tqdm(total=len(seqs) * 20, desc="identify", unit="rollout", disable=not progress) as b:
        h = horizon if by == "particles" else None
        fit = identify_viscosity(model, seqs, n_given, progress=b, error=error, horizon=h)
    fitted = np.array(fit).reshape(len(splits), n).T  # [starts, levels]
    true = np.array(RESPONSE_VISCOSITIES)
    within = np.abs(np.log10(fitted) - np.log10(true)[None]) <= math.log10(1.3)
    sp = [spearman(row, true) for row in fitted]
    return {
        "by": by,
        "horizon": (horizon or 0) if by == "particles" else 0,
        "fitted": fitted.tolist(),
        "within_1.3x": float(within.mean()),
        "spearman": sp,
        "spearman_min": float(np.min([_ranked(x) for x in sp])),
        "spearman_mean": float(np.mean([_ranked(x) for x in sp])),
        "unranked_starts": sum(1 for x in sp if _unranked(x)),
    }


def learned_report(
    simulator: str,
    data: Path,
    out: Path,
    n_starts: int,
    frames: int = 25,
    n_given: int = 2,
    preset: str = "small",
    progress: bool = True,
    stage_b: dict | None = None,
) -> dict:
    """``liphys learn PARTICLES`` (the method, ``ours``) with the probabilistic
    ``simulator`` on each of the first ``n_starts`` starts of a response set at every
    viscosity, its first ``frames`` frames observed; the fluids are kept under ``out``
    (``<start>_<split>``; a rerun reuses the finished ones). Per start: the viscosity
    read from the adapted latents (the mean over particles of ν_i = g(z_i) of Stage B's
    posterior; a model whose transition reads no viscosity gives none) and its Spearman
    correlation with the truth; and the transfer table: each learned fluid simulates the
    next start of the set (another body) at every viscosity, from its first ``n_given``
    frames, one-to-one error in mm, and whether its own viscosity's column is the lowest
    of its row."""
    from liphys.stages import load_simulator
    from liphys.stages.learn import learn_particles
    from liphys.stages.stage_b import load_posterior

    sets = load_response_set(data)
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]
    starts = [s["scene"] for s in sets[splits[0]]]
    if not 1 <= n_starts <= len(starts):
        raise ConfigError(f"--learn {n_starts}: the response set has {len(starts)} starts")
    out = Path(out)
    rows = []
    bar = tqdm(total=n_starts * len(splits), desc="learn", unit="fluid", disable=not progress)
    try:
        for a in range(n_starts):
            b = (a + 1) % len(starts)
            read, table = [], []
            for sp in splits:
                fluid = out / f"{starts[a]}_{sp}"
                learn_particles(
                    Path(data) / f"{sp}.h5", simulator, fluid, scene=starts[a], preset=preset,
                    frames=frames, progress=False, stage_b=stage_b,
                )  # fmt: skip
                model, _ = load_simulator(fluid)
                model.eval()
                if getattr(model, "reads_viscosity", False):
                    mu, _ = load_posterior(fluid / "stage_b")
                    read.append(float(model.transition.viscosity(mu).mean()))
                items = [rollout_item(sets[s][b]) for s in splits]
                T = int(items[0]["pos"].shape[0])
                preds = batched_rollout(model, items, n_given, T - n_given, False)
                table.append(
                    [1000 * float(per_frame_one_to_one(p[n_given:], sets[s][b]["pos"][n_given:]
                     ).mean()) for p, s in zip(preds, splits, strict=True)]
                )  # fmt: skip
                bar.update(1)
            diag = [int(np.argmin(r)) == i for i, r in enumerate(table)]
            rows.append({
                "start": starts[a],
                "transfer_to": starts[b],
                "viscosity_read": read or None,
                "spearman": spearman(read, RESPONSE_VISCOSITIES) if read else None,
                "transfer_mm": table,
                "diagonal_lowest": int(sum(diag)),
            })  # fmt: skip
    finally:
        bar.close()
    # A start whose readings do not rank (all tied) has no order: 0 in the minimum and
    # the mean, not skipped.
    sp = [_ranked(r["spearman"]) for r in rows if r["spearman"] is not None]
    read = [r["viscosity_read"] for r in rows if r["viscosity_read"]]
    true = np.log10(RESPONSE_VISCOSITIES)
    within = [
        abs(math.log10(x) - t) <= math.log10(1.3)
        for r in read
        for x, t in zip(r, true, strict=True)
    ]
    return {
        "simulator": str(simulator),
        "frames": frames,
        "stage_b": dict(stage_b or {}),
        "n_given": n_given,
        "starts": rows,
        "spearman_min": float(np.min(sp)) if sp else None,
        "spearman_mean": float(np.mean(sp)) if sp else None,
        "unranked_starts": sum(1 for r in rows if _unranked(r["spearman"])),
        "within_1.3x": float(np.mean(within)) if within else None,
        "diagonal_lowest_min": min(r["diagonal_lowest"] for r in rows),
    }


def learned_markdown(rep: dict) -> str:
    """A learned report (``learned_report``) as Markdown."""
    nus = ", ".join(f"{x:g}" for x in RESPONSE_VISCOSITIES)
    lines = [
        f"Fluids learned from particles with {rep['simulator']} ({rep['frames']} frames "
        f"observed), at ν {nus}:",
        "",
        "| start | ν read from the adapted latents | Spearman | transfer to | rows whose own ν "
        "is lowest |",
        "|---|---|---:|---|---:|",
    ]
    for r in rep["starts"]:
        read = (
            "-" if not r["viscosity_read"] else ", ".join(f"{x:.3g}" for x in r["viscosity_read"])
        )
        sp = r["spearman"]
        sp = "-" if sp is None else "none (the readings tie)" if math.isnan(sp) else f"{sp:.2f}"
        lines.append(
            f"| {r['start']} | {read} | {sp} | {r['transfer_to']} | {r['diagonal_lowest']} of "
            f"{len(r['transfer_mm'])} |"
        )
    for r in rep["starts"]:
        lines += [
            "",
            f"Transfer table, fluids from {r['start']} simulating {r['transfer_to']} (one-to-one "
            "mm; row: the fluid's ν, column: the scene's):",
            "",
            "| learned at \\ scene at | "
            + " | ".join(f"{x:g}" for x in RESPONSE_VISCOSITIES)
            + " |",
            "|---|" + "---:|" * len(RESPONSE_VISCOSITIES),
        ]
        for nu, row in zip(RESPONSE_VISCOSITIES, r["transfer_mm"], strict=True):
            best = int(np.argmin(row))
            cells = [f"**{x:.1f}**" if j == best else f"{x:.1f}" for j, x in enumerate(row)]
            lines.append(f"| {nu:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
