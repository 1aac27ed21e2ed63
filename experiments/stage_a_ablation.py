"""Which lever of the Stage A recipe does what: short CConv runs on the ``small`` dataset,
each with one lever of the ``small`` preset's recipe turned off, and the paper's plain
recipe, all with the same seed and budget, evaluated on the first test scenes.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/stage_a_ablation.py \\
        --data data/small/particles --out runs/ablation [--iterations 250] [--scenes 6]

Each row is ``liphys train simulator ... --model cconv --preset small --iterations N``
plus the flags shown, then ``liphys evaluate particles RUN --scenes S``. Finished runs
and evaluations are kept, so a rerun after an interruption goes on where it stopped.
Writes ``OUT/ablation.md`` and ``OUT/ablation.json``. Not part of ``make bench`` (about
6 minutes a row on one core at the defaults).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from liphys.pretrained import training_seconds

LIPHYS = [sys.executable, "-m", "liphys.cli"]

VARIANTS = [
    ("recipe (warm start, noise, rotation, 2+3 window, position gradients)", []),
    ("no warm start (random initial weights)", ["--init", "none"]),
    ("no input noise", ["--noise", "0"]),
    ("2+2 window (the paper's)", ["--window", "2", "2"]),
    ("no position gradients between steps", ["--no-position-grad"]),
    (
        "the paper's plain recipe (random init, no noise, no rotation, 2+2, lr 1e-3)",
        ["--init", "none", "--noise", "0", "--no-rotate", "--window", "2", "2", "--lr", "1e-3"],
    ),
]


def _slug(i: int) -> str:
    return f"v{i}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/small/particles"))
    ap.add_argument("--out", type=Path, default=Path("runs/ablation"))
    ap.add_argument("--iterations", type=int, default=250)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--only", type=int, nargs="*", default=None, help="variant indices")
    ap.add_argument("--rotate-row", action="store_true", help="also the row without rotation")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    variants = VARIANTS + ([("no rotation", ["--no-rotate"])] if args.rotate_row else [])
    for i, (label, flags) in enumerate(variants):
        if args.only is not None and i not in args.only:
            continue
        run, ev = args.out / _slug(i), args.out / f"{_slug(i)}_eval"
        train = [
            *LIPHYS,
            "train",
            "simulator",
            "--data",
            str(args.data),
            "--model",
            "cconv",
            "--preset",
            "small",
            "--iterations",
            str(args.iterations),
            "--quiet",
            *flags,
        ]
        t = time.perf_counter()
        if not (run / "config.json").exists():
            subprocess.run([*train, "--out", str(run)], check=True)
        elif not (run / "checkpoints" / f"step_{args.iterations:07d}.pt").exists():
            subprocess.run(
                [*LIPHYS, "train", "simulator", "--resume", str(run), "--quiet"], check=True
            )
        train_s = time.perf_counter() - t
        if not (ev / "table2.json").exists():
            subprocess.run(
                [
                    *LIPHYS,
                    "evaluate",
                    "particles",
                    str(run),
                    "--data",
                    str(args.data),
                    "--scenes",
                    str(args.scenes),
                    "--no-constant-velocity",
                    "--rollouts",
                    "0",
                    "--quiet",
                    "--out",
                    str(ev),
                ],
                check=True,
                stdout=subprocess.DEVNULL,
            )
        res = json.loads((ev / "table2.json").read_text())
        r = res["methods"][0]
        r = {k: r[k] for k in ("d1_mm", "d2_mm", "dbar_mm", "escaped_pct")} | {
            "worst_escaped_pct": max(s["escaped_pct"] for s in r["per_scene"])
        }
        wall = training_seconds(run)
        rows.append(
            {
                "variant": label,
                "flags": " ".join(flags),
                "train_s": round(wall, 1),
                "this_call_s": round(train_s, 1),
                **r,
            }
        )
        print(
            f"{label}: d1 {r['d1_mm']:.2f} mm, dbar {r['dbar_mm']:.1f} mm, "
            f"escaped {r['escaped_pct']:.1f} %",
            flush=True,
        )
    lines = [
        "| variant | flags | d_{t+1} (mm) | d_{t+2} (mm) | d̄ (mm) | escaped (%) | "
        "worst scene escaped (%) | train s |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        flags = f"`{r['flags']}`" if r["flags"] else "(none)"
        lines.append(
            f"| {r['variant']} | {flags} | {r['d1_mm']:.2f} | {r['d2_mm']:.2f} | "
            f"{r['dbar_mm']:.1f} | {r['escaped_pct']:.1f} | {r['worst_escaped_pct']:.1f} | "
            f"{r['train_s']:.0f} |"
        )
    (args.out / "ablation.md").write_text("\n".join(lines) + "\n")
    (args.out / "ablation.json").write_text(json.dumps(rows, indent=2))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
