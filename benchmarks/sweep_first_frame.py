"""Which Sys-ID viscosity best explains a video, from `learn`'s own first two stages
alone: the estimated first frame and the renderer warmed up on it (the same functions,
preset and seed as `liphys learn`), then `liphys evaluate sweep`'s error curve on fixed
rays. No Stage B or C runs, so it takes minutes, not the half hour of a `learn`.

    .venv/bin/python benchmarks/sweep_first_frame.py VIDEO [VIDEO ...] --renderer RUN --out DIR

Writes ``DIR/<video name>/`` (``initial/``, ``renderer/``, a minimal ``fluid.json``) and
``DIR/sweep_<video name>.json``, and prints each video's curve.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from liphys.stages.baselines import sysid_sweep
from liphys.stages.learn import _default_frames, _first_frame_and_renderer, _video, learn_preset
from liphys.stages.stage_a import load_simulator
from liphys.stages.stage_b import observed_frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("videos", nargs="+")
    ap.add_argument("--renderer", required=True, help="pretrained renderer (run or name)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--simulator", default="small-sysid")
    ap.add_argument("--preset", default="small")
    ap.add_argument(
        "--viscosity", type=float, nargs="+", default=[0.02, 0.04, 0.065, 0.08, 0.12, 0.2, 0.3]
    )
    args = ap.parse_args()
    sim, _ = load_simulator(args.simulator)
    for video in map(Path, args.videos):
        video = video.resolve()
        out = Path(args.out) / video.name
        out.mkdir(parents=True, exist_ok=True)
        v = _video(video, None, sim)
        obs = observed_frames(v, _default_frames(learn_preset(args.preset), v))
        _x0, warm, _ = _first_frame_and_renderer(
            v, video, video, args.renderer, out, args.preset, 0, False
        )
        est = json.loads((out / "initial" / "estimate.json").read_text())
        info = {"request": {"video": str(video)}, "observed_frames": [obs[0], obs[-1]]}
        (out / "fluid.json").write_text(json.dumps(info))
        res = sysid_sweep(out, args.simulator, args.viscosity, progress=False)
        (Path(args.out) / f"sweep_{video.name}.json").write_text(json.dumps(res, indent=1))
        curve = ", ".join(f"{r['viscosity']:g}: {r['photometric']:.6f}" for r in res["rows"])
        n = est["estimate"]["n_particles"]
        print(f"{video.name}: {n} particles, renderer {warm.get('psnr'):.2f} dB; "
              f"best viscosity {res['best_viscosity']:g} ({curve})", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
