"""How far can the latent move a rollout through the renderer? The photometric error of
a learned fluid's video when every particle's latent mean is set to where the Stage A
viscosity probe reads a given viscosity (along the probe's direction, from the Stage B
posterior's mean), next to the Sys-ID sweep's curve of the same video.

    .venv/bin/python experiments/latent_reach.py FLUID --simulator RUN --probe PROBE.json

``FLUID``: a ``liphys learn`` folder (its first frame, renderer and Stage B posterior);
``RUN``: the probabilistic Stage A model it was learned with; ``PROBE.json``:
``liphys evaluate probe RUN --out PROBE.json``. Latent means only (no sampling), fixed
rays (as ``evaluate sweep``), so the curve has no gradient or sampling noise.
``--dim0-viscosity NU ...``: for a model warm-started from a Sys-ID model (``--init
SYSID``), latent dimension 0 set where the Sys-ID model read those viscosities.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from liphys.models.simulator import to_unit
from liphys.stages.learn import fluid_inputs
from liphys.stages.stage_a import SYSID_LATENT_DIMS, load_simulator
from liphys.stages.stage_b import StageB, StageBConfig, load_posterior


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fluid")
    ap.add_argument("--simulator", required=True)
    ap.add_argument("--probe", required=True)
    ap.add_argument("--viscosity", type=float, nargs="*", default=[0.02, 0.08, 0.2, 0.3])
    ap.add_argument(
        "--shift", type=float, nargs="*", default=[-1.0, 1.0],
        help="also: latent means moved this far along the probe's unit direction",
    )  # fmt: skip
    ap.add_argument(
        "--dim0-viscosity", type=float, nargs="*", default=[],
        help="also: latent dimension 0 set, on every particle, to where a Sys-ID model reads "
        "each of these viscosities (for a model warm-started with --init SYSID)",
    )  # fmt: skip
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    fluid = Path(args.fluid)
    info, video, x0, renderer = fluid_inputs(fluid)
    sim, _ = load_simulator(args.simulator)
    a, b = info["observed_frames"]
    fit = StageB(sim, renderer, video, x0, StageBConfig(iterations=1), list(range(a, b + 1)))
    mu, _ = load_posterior(fluid / "stage_b")
    coef = np.asarray(json.loads(Path(args.probe).read_text())["coef"], float)
    w, c0 = coef[:-1], coef[-1]
    m0 = mu.mean(0).numpy()
    rows = [{"viscosity_read": float(w @ m0 + c0), "shift": 0.0, "what": "Stage B posterior"}]
    with torch.no_grad():
        fit.posterior.mu.copy_(mu)
        rows[0]["photometric"] = fit.evaluate()["photometric"]
        for nu in args.viscosity:
            s = (nu - c0 - w @ m0) / (w @ w)  # move along w until the probe reads nu
            fit.posterior.mu.copy_(mu + torch.as_tensor(s * w, dtype=mu.dtype))
            rows.append({"viscosity_read": nu, "shift": float(s * np.linalg.norm(w)),
                         "photometric": fit.evaluate()["photometric"]})  # fmt: skip
            print(
                f"probe reads {nu:g}: latent shifted {rows[-1]['shift']:+.3f}, "
                f"photometric {rows[-1]['photometric']:.6f}",
                flush=True,
            )
        u = w / np.linalg.norm(w)
        for d in args.shift:  # the prior's own scale (its sigma is about 0.7)
            fit.posterior.mu.copy_(mu + torch.as_tensor(d * u, dtype=mu.dtype))
            rows.append({"viscosity_read": float(w @ (m0 + d * u) + c0), "shift": d,
                         "photometric": fit.evaluate()["photometric"]})  # fmt: skip
            print(f"latent shifted {d:+g} along the probe (it reads "
                  f"{rows[-1]['viscosity_read']:.2f}): photometric {rows[-1]['photometric']:.6f}",
                  flush=True)  # fmt: skip
        for nu in args.dim0_viscosity:
            m = mu.clone()
            m[:, SYSID_LATENT_DIMS[0]] = to_unit(nu, sim.config.viscosity_range)
            fit.posterior.mu.copy_(m)
            rows.append({"dim0_viscosity": nu, "photometric": fit.evaluate()["photometric"]})
            print(f"latent dimension 0 at Sys-ID's viscosity {nu:g}: photometric "
                  f"{rows[-1]['photometric']:.6f}", flush=True)  # fmt: skip
    print(f"Stage B posterior (probe reads {rows[0]['viscosity_read']:.3f}): "
          f"photometric {rows[0]['photometric']:.6f}")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps({"fluid": str(fluid), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
