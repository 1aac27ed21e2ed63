"""How well does PAC-NeRF's MPM identify a DFSPH fluid's viscosity from perfect particles?

For each start of the response set and each of its viscosities, ``learn PARTICLES
--method pacnerf`` (the MPM's ν searched over 0.005-0.8 on the one-to-one particle
error of the observed frames); then, per start, the fitted ν against the truth: within a
factor 1.3, |Δlog10 ν| and Spearman. Every learn folder is resumable, so a rerun only
fits what is missing.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/pacnerf_particles.py --starts 0 1 2 \\
        --data data/small/response --out runs/pac --json runs/pac/summary.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from liphys.stages.learn import learn_particles

VISCOSITIES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/small/response"))
    ap.add_argument("--starts", type=int, nargs="+", default=[0])
    ap.add_argument("--simulator", default="small-sysid-drift", help="whose radius and dt")
    ap.add_argument("--out", type=Path, default=Path("runs/pac"))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    rows = []
    for s in a.starts:
        fitted = []
        for nu in VISCOSITIES:
            out = a.out / f"s{s:02d}_{nu:g}"
            fluid = learn_particles(
                a.data / f"nu{nu:g}.h5", a.simulator, out, scene=f"start_{s:02d}",
                method="pacnerf", progress=False,
            )  # fmt: skip
            fitted.append(float(fluid["properties"]["viscosity"]))
        err = [abs(math.log10(f / t)) for f, t in zip(fitted, VISCOSITIES, strict=True)]
        rho = float(spearmanr(VISCOSITIES, fitted).statistic)
        rows.append({"start": s, "fitted": fitted, "abs_dlog10": err, "spearman": rho})
        print(f"start_{s:02d}: fitted " + ", ".join(f"{f:.3g}" for f in fitted)
              + f"; within 1.3x {sum(e <= math.log10(1.3) for e in err)} of 6; "
              f"median |dlog10| {np.median(err):.3f}; Spearman {rho:.2f}")  # fmt: skip
    err = [e for r in rows for e in r["abs_dlog10"]]
    summary = {
        "pairs": len(err),
        "within_1.3x": float(np.mean([e <= math.log10(1.3) for e in err])),
        "within_2x": float(np.mean([e <= math.log10(2.0) for e in err])),
        "median_abs_dlog10": float(np.median(err)),
        "spearman_min": min(r["spearman"] for r in rows),
        "rows": rows,
    }
    print(f"{len(err)} pairs: within 1.3x {summary['within_1.3x']:.0%}, within 2x "
          f"{summary['within_2x']:.0%}, median |dlog10| {summary['median_abs_dlog10']:.3f}, "
          f"Spearman min {summary['spearman_min']:.2f}")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
