"""Which Sys-ID viscosity best explains a video, from `learn`'s own first two stages
alone: `liphys learn VIDEO --stop-after renderer` (the estimated first frame and the
renderer warmed up on it), then `liphys evaluate sweep`'s error curve on fixed rays. No
Stage B or C runs, so it takes minutes, not the half hour of a whole `learn`.

    .venv/bin/python experiments/sweep_first_frame.py VIDEO [VIDEO ...] --renderer RUN --out DIR

Writes ``DIR/<video name>/`` (a prepared fluid folder: ``initial/``, ``renderer/``,
``prepared.json``; ``learn --reuse`` takes it) and ``DIR/sweep_<video name>.json``, and
prints each video's curve.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from liphys.stages.learn import learn, sysid_sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("videos", nargs="+")
    ap.add_argument("--renderer", required=True, help="pretrained renderer (run or name)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--simulator", default="small-sysid-paper")
    ap.add_argument("--preset", default="small")
    ap.add_argument(
        "--viscosity", type=float, nargs="+", default=[0.02, 0.04, 0.065, 0.08, 0.12, 0.2, 0.3]
    )
    args = ap.parse_args()
    for video in map(Path, args.videos):
        out = Path(args.out) / video.name
        prepared = learn(
            video, args.simulator, args.renderer, out, preset=args.preset, progress=False,
            method="sysid", stop_after="renderer",
        )  # fmt: skip
        res = sysid_sweep(out, args.simulator, args.viscosity, progress=False)
        (Path(args.out) / f"sweep_{video.name}.json").write_text(json.dumps(res, indent=1))
        curve = ", ".join(f"{r['viscosity']:g}: {r['photometric']:.6f}" for r in res["rows"])
        psnr = prepared["renderer"].get("psnr")
        print(f"{video.name}: {prepared['n_particles']} particles, renderer {psnr:.2f} dB; "
              f"best viscosity {res['best_viscosity']:g} ({curve})", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
