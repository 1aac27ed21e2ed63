"""Calibrate the initial-state estimator's occupancy threshold on videos whose true
particles are known: particle count (against the truth's) and volume IoU of the
estimate at each threshold of the fitted field's voxel-long opacity (0 = the visual
hull alone).

    .venv/bin/python experiments/initial_threshold.py VIDEO [VIDEO ...] [--preset small]

Each video's truth is the particle file ``generate video`` leaves beside it
(``VIDEO.particles.h5``). Choose the threshold on training videos, then report it on
held-out ones; the field is fitted once per video and thresholded afterwards.
"""

from __future__ import annotations

import argparse

from scipy import ndimage

from liphys.presets import get_visual_preset
from liphys.render.video import truth_path
from liphys.stages.initial_state import compare_to_truth, estimate_initial, sample_particles
from liphys.stages.renderer import read_particles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("videos", nargs="+")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0, 0.05, 0.1, 0.2, 0.5])
    args = ap.parse_args()
    preset = get_visual_preset(args.preset)
    print("| video | true particles | " + " | ".join(f"{t:g}" for t in args.thresholds) + " |")
    print("|---|---:|" + "---:|" * len(args.thresholds))
    for video in args.videos:
        est = estimate_initial(video, preset, progress=False)
        truth = read_particles(truth_path(video))[0]
        cells = []
        for t in args.thresholds:
            occ = est.hull if t == 0 else ndimage.binary_fill_holes((est.alpha > t) & est.hull)
            x = sample_particles(occ, est.lo, est.voxel, est.radius, "random", 0)
            c = compare_to_truth(x, truth, est.radius)
            cells.append(f"{len(x) / len(truth):.3f} / {c['iou']:.3f}")
        print(f"| {video} | {len(truth)} | " + " | ".join(cells) + " |", flush=True)
    print("\ncells: estimated / true particles, volume IoU; columns: opacity thresholds")


if __name__ == "__main__":
    main()
