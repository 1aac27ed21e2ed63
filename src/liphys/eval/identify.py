"""The identification benchmark from video (issue 25, ``liphys evaluate identify``).

Each fluid folder is one ``liphys learn`` of a video of ``generate identify``. Its true
viscosity is read from the video's true particles (``VIDEO.particles.h5``), never from
the fluid. Its fitted one is the Sys-ID fit (``fluid.json``'s ``properties``) or, for the
method, the mean over particles of ν_i = g(z_i) of Stage B's adapted posterior (a model
whose transition reads no viscosity gives none). Fluids are grouped by method; per
method the report gives |Δlog₁₀ ν| per fluid and the Spearman correlation with the truth
over its fluids; and the transfer table: fluid i run in the geometry and boundary scenes
of every viscosity j of the benchmark from their first frame, by d̄ and by the one-to-one
error, with whether each row is lowest at its own viscosity, and whether each column (the
scenes at one viscosity) is simulated best by the fluid learned at that viscosity.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from liphys.data.files import write_bytes_atomic, write_json_atomic
from liphys.data.h5 import split_frames
from liphys.errors import ConfigError, DatasetError
from liphys.eval.particles import EvalSettings, evaluate_particles
from liphys.eval.response import spearman

IDENTIFY_SETS = ("geometry", "boundary")
"""The benchmark's scenes a learned fluid is run in, at every viscosity."""


def fluid_truth(fluid: Path) -> tuple[str, float]:
    """(method, true viscosity) of a fluid folder learned from a benchmark video."""
    from liphys.data.h5 import ParticleFile
    from liphys.render.video import truth_path

    info_path = Path(fluid) / "fluid.json"
    if not info_path.is_file():
        raise ConfigError(f"{fluid}: no fluid.json; give folders written by liphys learn")
    info = json.loads(info_path.read_text())
    video = Path(info["request"]["video"])
    truth = truth_path(video)
    if not truth.is_file():
        raise DatasetError(
            f"{fluid} was learned from {video}, which has no true particles beside it "
            f"({truth.name}); learn the videos of liphys generate identify"
        )
    with ParticleFile(truth) as pf:
        rec = pf.read(pf.scenes[0])
    nus = np.unique(np.asarray(rec.viscosity, np.float64))
    if len(nus) != 1:
        raise DatasetError(f"{truth}: {len(nus)} fluids in one video; the benchmark has one")
    return str(info["request"].get("method", "ours")), float(f"{nus[0]:.6g}")  # float32 on disk


def fitted_viscosity(fluid: Path, model=None) -> float | None:
    """The viscosity a fluid folder was fitted to (see the module docstring); ``model``:
    its simulator, where the caller has loaded it."""
    from liphys.stages import load_simulator
    from liphys.stages.stage_b import load_posterior

    info = json.loads((Path(fluid) / "fluid.json").read_text())
    if "properties" in info:
        return float(info["properties"]["viscosity"])
    if model is None:
        model, _ = load_simulator(fluid)
    if not getattr(model, "reads_viscosity", False) or not (Path(fluid) / "stage_b").is_dir():
        return None
    mu, _ = load_posterior(Path(fluid) / "stage_b")
    return float(model.transition.viscosity(mu).mean())


def benchmark_viscosities(data: Path) -> list[float]:
    """The viscosities of ``data/particles``'s geometry splits, ascending."""
    folder = Path(data) / "particles"
    nus = sorted(float(p.stem.split("_nu")[1]) for p in folder.glob("geometry_nu*.h5"))
    if not nus:
        raise DatasetError(
            f"{folder}: no geometry_nu*.h5; make the benchmark with liphys generate identify "
            f"--out {data}"
        )
    return nus


def evaluate_identify(
    fluids: list[Path],
    data: Path,
    out: Path,
    scenes: int | None = None,
    samples: int = 1,
    workers: int = 1,
    progress: bool = True,
    transfer: bool = True,
) -> dict:
    """The report (see the module docstring), written as ``identify.json``,
    ``identify.md`` and ``identify.png`` under ``out``. ``transfer=False`` reads the
    fitted viscosities alone (seconds) and leaves the transfer table out."""
    from liphys.stages import load_simulator

    if not fluids:
        raise ConfigError("give at least one learned fluid folder")
    data, out = Path(data), Path(out)
    nus = benchmark_viscosities(data)
    rows = []
    for f in fluids:  # every fluid is checked before the first rollout
        method, truth = fluid_truth(f)
        rows.append({"fluid": str(f), "method": method, "true_viscosity": truth})
    for r in rows:
        model, _ = load_simulator(r["fluid"])
        nu = fitted_viscosity(Path(r["fluid"]), model)
        r["fitted_viscosity"] = nu
        r["abs_dlog10"] = None if nu is None else abs(math.log10(nu / r["true_viscosity"]))
        if not transfer:
            r["transfer"] = r["own_column"] = r["own_lowest"] = None
            continue
        sample = model.config.kind in ("probabilistic", "global_latent") and samples > 1
        table = {"dbar_mm": [], "one_mm": []}
        for nu_j in nus:
            got = {"dbar_mm": [], "one_mm": []}
            for kind in IDENTIFY_SETS:
                split = data / "particles" / f"{kind}_nu{nu_j:g}.h5"
                n = split_frames(split)
                settings = EvalSettings(scenes=scenes or 10**9, samples=samples, n_given=1,
                                        rollout_steps=n - 1, short_stride=10)  # fmt: skip
                res, _ = evaluate_particles([("fluid", r["fluid"], model, sample)], split,
                                            settings, None, 0, progress, workers)  # fmt: skip
                got["dbar_mm"].append(res[0]["dbar_mm"])
                got["one_mm"].append(res[0]["one_mm"])
            for k in table:
                table[k].append(float(np.mean(got[k])))
        r["transfer"] = table
        own = int(np.argmin([abs(math.log(x / r["true_viscosity"])) for x in nus]))
        r["own_column"] = own
        r["own_lowest"] = {k: int(np.argmin(v)) == own for k, v in table.items()}
    methods = {}
    for m in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == m]
        fit = [r for r in mine if r["fitted_viscosity"] is not None]
        methods[m] = {
            "fluids": len(mine),
            "mean_abs_dlog10": float(np.mean([r["abs_dlog10"] for r in fit])) if fit else None,
            "within_1.3x": float(np.mean([r["abs_dlog10"] <= math.log10(1.3) for r in fit]))
            if fit else None,
            "spearman": spearman([r["fitted_viscosity"] for r in fit],
                                  [r["true_viscosity"] for r in fit]) if len(fit) > 1 else None,
            "own_lowest_one": int(sum(r["own_lowest"]["one_mm"] for r in mine))
            if transfer else None,
            "own_lowest_dbar": int(sum(r["own_lowest"]["dbar_mm"] for r in mine))
            if transfer else None,
            **(_own_columns(mine, nus) if transfer else {}),
        }  # fmt: skip
    report = {"data": str(data), "viscosities": nus, "scenes_per_set": scenes,
              "fluids": rows, "methods": methods}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "identify.json", report)
    write_bytes_atomic(out / "identify.md", identify_markdown(report).encode())
    plot_identify(report, out / "identify.png")
    return report


def _own_columns(mine: list[dict], nus: list[float]) -> dict:
    """The transfer table read by column: of the scenes at each ν that is one fluid's of
    ``mine`` (its ``own_column``, as the rows read it), whether that fluid simulates them
    best among ``mine`` (the fluid learned from the right video is the best simulator of
    that viscosity's scenes), by each error; ``columns``: how many columns have one such
    fluid."""
    got = {"columns": 0, "own_best_column_one": 0, "own_best_column_dbar": 0}
    for j in range(len(nus)):
        own = [i for i, r in enumerate(mine) if r["own_column"] == j]
        if len(own) != 1:
            continue
        got["columns"] += 1
        for key, name in (("one_mm", "own_best_column_one"), ("dbar_mm", "own_best_column_dbar")):
            col = [r["transfer"][key][j] for r in mine]
            got[name] += int(int(np.argmin(col)) == own[0])
    return got


def identify_markdown(rep: dict) -> str:
    """An identification report as Markdown."""
    nus = rep["viscosities"]
    lines = [
        "| method | fluids | mean abs Δlog10 ν | within 1.3x | Spearman | rows lowest at own ν "
        "(one-to-one / d̄) | columns best by own fluid (one-to-one / d̄) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]

    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    for m, s in rep["methods"].items():
        lines.append(
            f"| {m} | {s['fluids']} | {num(s['mean_abs_dlog10'], '.3f')} | "
            f"{num(s['within_1.3x'], '.0%')} | {num(s['spearman'], '.2f')} | "
            + ("-" if s["own_lowest_one"] is None else
               f"{s['own_lowest_one']} / {s['own_lowest_dbar']} of {s['fluids']}") + " | "
            + ("-" if not s.get("columns") else
               f"{s['own_best_column_one']} / {s['own_best_column_dbar']} of {s['columns']}")
            + " |"
        )  # fmt: skip
    lines += ["", "| fluid | method | true ν | fitted ν | abs Δlog10 |", "|---|---|---:|---:|---:|"]
    for r in rep["fluids"]:
        lines.append(
            f"| {Path(r['fluid']).name} | {r['method']} | {r['true_viscosity']:g} | "
            f"{num(r['fitted_viscosity'], '.4g')} | {num(r['abs_dlog10'], '.3f')} |"
        )
    for key, what in (("one_mm", "one-to-one error"), ("dbar_mm", "d̄")):
        if any(r["transfer"] is None for r in rep["fluids"]):
            break  # evaluate identify --no-transfer
        lines += [
            "",
            f"Transfer, {what} in mm (row: the fluid, column: the scenes' ν; geometry and "
            "boundary sets averaged; bold: the row's lowest):",
            "",
            "| fluid (true ν) | " + " | ".join(f"{x:g}" for x in nus) + " |",
            "|---|" + "---:|" * len(nus),
        ]
        for r in rep["fluids"]:
            row = r["transfer"][key]
            best = int(np.argmin(row))
            cells = [f"**{x:.1f}**" if j == best else f"{x:.1f}" for j, x in enumerate(row)]
            lines.append(
                f"| {Path(r['fluid']).name} ({r['true_viscosity']:g}) | " + " | ".join(cells) + " |"
            )
    return "\n".join(lines) + "\n"


def plot_identify(rep: dict, path: Path) -> None:
    """Fitted against true ν per method (log-log), and each fluid's transfer row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from liphys.viz import _save

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    nus = rep["viscosities"]
    a.plot([min(nus), max(nus)], [min(nus), max(nus)], "k--", lw=1, label="truth")
    for m in rep["methods"]:
        fit = [r for r in rep["fluids"] if r["method"] == m and r["fitted_viscosity"]]
        if fit:
            a.plot([r["true_viscosity"] for r in fit], [r["fitted_viscosity"] for r in fit],
                   "o", label=m)  # fmt: skip
    a.set(xscale="log", yscale="log", xlabel="true ν", ylabel="fitted ν",
          title="identification from video")  # fmt: skip
    a.legend(fontsize=8)
    rows = [r for r in rep["fluids"] if r["transfer"] is not None]
    for r in rows:
        b.plot(nus, r["transfer"]["one_mm"], "-o", ms=3,
               label=f"{r['method']} ν {r['true_viscosity']:g}")  # fmt: skip
    b.set(xscale="log", xlabel="the scenes' ν", ylabel="one-to-one error, mm",
          title="each learned fluid in new scenes" if rows else "(no transfer table)")  # fmt: skip
    if rows:
        b.legend(fontsize=6)
    _save(fig, path)
