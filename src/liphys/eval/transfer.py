"""Tables 3, 4 and 6: learned fluids in scenes they never saw, against baselines.

For each hidden property set (``rho2000_nu0.065``, ...) there is a fluid learned from
that set's Cuboid video (``liphys learn``) and the evaluation sets of ``liphys generate
eval-sets``:

- **Table 3** (novel geometries and boundaries): ``geometry_<props>`` (Bunny, Sphere,
  Dam Break in the default box) and ``boundary_<props>`` (Dam Break in the pillar box),
  every method given the true first frame (positions and velocities) and rolled out to
  the scene's end;
- **Table 4** (future prediction on the observed scene): ``cuboid_<props>``, every
  method given the true first ``future_given`` frames (the paper: 50) and predicting the
  rest (the last 10 of 60).
- **Section 5.3** (two fluids, the property set ``twofluid``): a fluid learned from the
  ``twofluid_observed`` video with ``learn --bodies 2``, in ``twofluid_geometry`` (new
  bodies, table ``twofluid``) and the observed scene's future (``twofluid_future``); each
  particle's body comes from the scene file's ``body_index``.

Rows: each baseline (a Stage A run or shipped name, the same model for every property
set), the learned fluid's Stage A model without adaptation (Table 6's "w/o Stages B and
C"; for a latent model only), and the learned fluid itself, labelled by the method that
learned it (``FLUID_LABELS``: a PAC-NeRF or Sys-ID fluid makes that baseline's row).
The metrics are Table 2's (d_{t+1}, d_{t+2} from true windows, d̄ over the rollout),
each in its own folder (``<split>/table2.*``), gathered in ``table3.*`` and
``table4.*``.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from liphys.data.files import json_text, write_bytes_atomic
from liphys.data.h5 import split_frames
from liphys.errors import ConfigError, DatasetError
from liphys.eval.particles import EvalSettings, evaluate_particles, method_label

OURS = "Ours (prior adapted to the video)"
UNADAPTED = "Ours without Stages B and C (the Stage A prior)"
FLUID_LABELS = {
    "ours": OURS,
    "no_stage_b": "Ours without Stage B",
    "neurofluid": "NeuroFluid (transition fine-tuned to the video)",
    "sysid": "Sys-ID (viscosity fitted to the video)",
    "pacnerf": "PAC-NeRF (MPM viscosity fitted to the video)",
}
"""The learned fluid's row, by the method ``learn`` ran (``fluid.json``'s request)."""
TABLE_SETS = (("table3", "geometry"), ("table3", "boundary"), ("table4", "cuboid"))
"""The evaluation sets of each table: split ``<set>_<properties>.h5``."""
TWO_FLUIDS = "twofluid"
"""The property set of Section 5.3's two fluids, whose splits are named on their own."""
FUTURE_TABLES = ("table4", "twofluid_future")
"""Tables that give the true first frames of the observed scene and predict the rest."""


def table_sets(tag: str) -> list[tuple[str, str, str]]:
    """``(table, set, split stem)`` of each evaluation set a fluid of property set ``tag``
    is measured on."""
    if tag == TWO_FLUIDS:
        return [("twofluid", "geometry", "twofluid_geometry"),
                ("twofluid_future", "observed", "twofluid_observed")]  # fmt: skip
    return [(table, kind, f"{kind}_{tag}") for table, kind in TABLE_SETS]


def _label(source: str, meta: dict) -> str:
    """The row label; a run or checkpoint also names its source."""
    label = method_label(meta)
    return label if meta.get("shipped") else f"{label} ({source})"


def fluid_row(fluid: Path) -> tuple[str, str | None]:
    """A learned fluid's row label (by the method that learned it) and, for a latent
    model, the Stage A model it was adapted from (the unadapted row's; else None)."""
    path = Path(fluid) / "fluid.json"
    if not path.is_file():
        raise ConfigError(f"{fluid}: not a learned fluid (no fluid.json); run liphys learn")
    d = json.loads(path.read_text())
    req = d.get("request", d)  # liphys before 2026-12-16 kept it at the top
    method = req.get("method", "ours")
    return FLUID_LABELS.get(method, OURS), (
        req["simulator"] if method in ("ours", "no_stage_b") else None
    )


def evaluate_transfer(
    fluids: dict[str, Path],
    eval_dir: Path,
    out: Path,
    baselines: tuple[str, ...] = ("small-cconv",),
    samples: int = 10,
    scenes: int | None = None,
    future_given: int | None = None,
    unadapted: bool = True,
    workers: int = 1,
    progress: bool = True,
    also: dict[str, dict[str, Path]] | None = None,
) -> dict:
    """Write Tables 3 and 4, and Section 5.3's for a ``twofluid`` fluid (Markdown, CSV,
    JSON), under ``out``; returns their rows.
    ``also``: more rows that differ by property set, label -> {props: fluid folder}
    (e.g. the Sys-ID baseline fitted to each video). ``future_given``: Table 4's true
    frames given (None: five sixths of the cuboid scene's frames, the paper's 50 of 60)."""
    from liphys.stages import load_simulator

    if not fluids:
        raise ConfigError("give at least one learned fluid: --fluid PROPS=FLUID")
    eval_dir, out = Path(eval_dir), Path(out)
    given_of = {}  # every set is checked before the first table is written
    for tag in fluids:
        for table, _, stem in table_sets(tag):
            split = eval_dir / f"{stem}.h5"
            if not split.is_file():
                raise DatasetError(
                    f"{split}: no such evaluation set; make them with liphys generate "
                    f"eval-sets --out {eval_dir}"
                )
            n = split_frames(split)
            if table not in FUTURE_TABLES:
                given = 1
            else:
                given = n * 5 // 6 if future_given is None else future_given
                if not 1 <= given < n:
                    raise ConfigError(
                        f"{split}: {n} frames, too few for --future-given {given} (the true "
                        f"frames given before the rollout); give at most --future-given "
                        f"{n - 1}, or leave it out to give five sixths of the frames"
                    )
            given_of[split] = (given, n)
    base = []
    for b in baselines:
        model, meta = load_simulator(b)
        base.append((_label(b, meta), str(b), model))
    tables: dict[str, list[dict]] = {"table3": [], "table4": []}
    for tag, fluid in fluids.items():
        ours, _ = load_simulator(fluid)
        methods = [(name, src, m, True) for name, src, m in base]
        fluid_label, src = fluid_row(fluid)
        if unadapted and src is not None:  # a latent model's Stage A prior
            methods.append((UNADAPTED, src, load_simulator(src)[0], True))
        for label, per_set in (also or {}).items():
            if tag in per_set:
                methods.append((label, str(per_set[tag]), load_simulator(per_set[tag])[0], True))
        methods.append((fluid_label, str(fluid), ours, True))
        for table, kind, stem in table_sets(tag):
            split = eval_dir / f"{stem}.h5"
            given, n = given_of[split]
            settings = EvalSettings(
                scenes=scenes or 10**9, samples=samples, n_given=given, rollout_steps=n - given,
                short_stride=10,
            )  # fmt: skip
            rows, _ = evaluate_particles(
                methods, split, settings, out / split.stem, 1, progress, workers
            )
            for r in rows:
                tables.setdefault(table, []).append({"set": kind, "properties": tag, **r})
    for name, rows in tables.items():
        _write(out, name, rows)
    return tables


def _cell(r: dict) -> str:
    one = f" ({r['one_mm']:.1f})" if "one_mm" in r else ""
    if r["samples"] > 1:
        return f"{r['dbar_mm']:.2f} ± {r['dbar_std_mm']:.2f}{one}"
    return f"{r['dbar_mm']:.2f}{one}"


def table_markdown(rows: list[dict]) -> str:
    """One row per method, one column per (set, properties): d̄ in mm, and in brackets
    the one-to-one error averaged over the rollout."""
    cols = list(dict.fromkeys((r["set"], r["properties"]) for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    cells = {(r["method"], r["set"], r["properties"]): _cell(r) for r in rows}
    head = "| d̄ (one-to-one), mm | " + " | ".join(f"{s} {p}" for s, p in cols) + " |"
    lines = [head, "|---|" + "---:|" * len(cols)]
    for m in methods:
        vals = [cells.get((m, s, p), "") for s, p in cols]
        lines.append(f"| {m} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def _write(out: Path, name: str, rows: list[dict]) -> None:
    if not rows:
        return
    out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out / f"{name}.md", table_markdown(rows).encode())
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(out / f"{name}.csv", fh.getvalue().encode())
    write_bytes_atomic(out / f"{name}.json", json_text(rows).encode())
