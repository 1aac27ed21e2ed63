"""Stage B from a smaller starting σ: can the visual posterior find the latent's reach?

    .venv/bin/python experiments/stage_b_sigma.py FLUID --simulator RUN --init-std 0.1 --out DIR

``FLUID``: a prepared or learned fluid folder (its first frame and warmed-up renderer,
``liphys learn --stop-after renderer``); ``RUN``: the Stage A model. Runs Stage B at the
``small`` learn preset with only ``init_std`` changed, writes ``DIR`` (the Stage B run)
and prints the photometric error before and after, the posterior's mean latent and, for
a model warm-started from a Sys-ID model (``--init SYSID``), the viscosity its latent
dimension 0 stands for there.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from liphys.models.simulator import from_unit
from liphys.stages.learn import fluid_inputs, learn_preset
from liphys.stages.stage_a import SYSID_LATENT_DIMS, load_simulator
from liphys.stages.stage_b import StageB


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fluid")
    ap.add_argument("--simulator", required=True)
    ap.add_argument("--init-std", type=float, default=0.1)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    info, video, x0, renderer = fluid_inputs(args.fluid)
    sim, _ = load_simulator(args.simulator)
    cfg = replace(learn_preset("small").stage_b, init_std=args.init_std)
    if args.iterations:
        cfg = replace(cfg, iterations=args.iterations)
    a, b = info["observed_frames"]
    fit = StageB(sim, renderer, video, x0, cfg, list(range(a, b + 1)), run=Path(args.out))
    m = fit.fit(progress=False)
    z0 = m["latent_mean"][SYSID_LATENT_DIMS[0]]
    m["dim0_viscosity"] = from_unit(z0, sim.config.viscosity_range)
    m["init_std"] = args.init_std
    (Path(args.out) / "summary.json").write_text(json.dumps(m, indent=1))
    print(f"{args.fluid}: photometric {m['photometric_before']:.6f} -> "
          f"{m['photometric_after']:.6f}; latent mean {[round(x, 3) for x in m['latent_mean']]}; "
          f"dimension 0 reads viscosity {m['dim0_viscosity']:.3f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
