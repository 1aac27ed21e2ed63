"""Where should Stage B's latent search start its other latent dimensions? For a model
whose latent dimension 0 reads viscosity, the search (``--b-latent-search``) sets that
dimension on every particle to the reading whose rollout fits the observation best. The
other dimensions start at 0 (``--b-latent-init zero``) or at the prior's mean latents over
the model's own rollout (``prior``). This reads the search alone (no Adam) from perfect
particles of a response set, per start and viscosity, both ways.

    .venv/bin/python experiments/latent_init.py RUN --data data/small/response --starts 2 \\
        --frames 25 45 --out runs/latent_init.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from liphys.data.files import write_json_atomic
from liphys.eval.response import RESPONSE_VISCOSITIES, _ranked, response_split, spearman
from liphys.stages import load_simulator
from liphys.stages.stage_b import ParticleObservation, StageB, StageBConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="a run folder, checkpoint or shipped name (reads viscosity)")
    ap.add_argument("--data", type=Path, required=True, help="liphys generate response folder")
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--frames", type=int, nargs="+", default=[25], help="frames observed")
    ap.add_argument("--inits", nargs="+", default=["zero", "prior"], choices=["zero", "prior"])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sim, _ = load_simulator(args.model)
    sim.eval()
    rows = []
    starts = [f"start_{i:02d}" for i in range(args.starts)]
    for frames in args.frames:
        for init in args.inits:
            for start in starts:
                read, t0 = [], time.perf_counter()
                for nu in RESPONSE_VISCOSITIES:
                    obs = ParticleObservation(
                        args.data / f"{response_split(nu)}.h5", start, frames=frames
                    )
                    cfg = StageBConfig(iterations=1, latent_search=True, latent_init=init)
                    fit = StageB(sim, None, obs, None, cfg)
                    fit.start()
                    read.append(fit.searched["viscosity"])
                rho = spearman(read, RESPONSE_VISCOSITIES)
                logs = [
                    abs(math.log10(r / t)) for r, t in zip(read, RESPONSE_VISCOSITIES, strict=True)
                ]
                rows.append({"frames": frames, "init": init, "start": start, "read": read,
                             "spearman": _ranked(rho), "within_1.3x": sum(x <= math.log10(1.3)
                             for x in logs) / len(logs),
                             "seconds": time.perf_counter() - t0})  # fmt: skip
                r = rows[-1]
                print(f"{frames} frames, {init}, {start}: "
                      + ", ".join(f"{x:.3g}" for x in read)
                      + f"; Spearman {r['spearman']:.2f}, within 1.3x {r['within_1.3x']:.0%}"
                      f" ({r['seconds']:.0f} s)", flush=True)  # fmt: skip
                write_json_atomic(args.out, {"model": str(args.model), "rows": rows})
    print(json.dumps({"wrote": str(args.out)}))


if __name__ == "__main__":
    main()
