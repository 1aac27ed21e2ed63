"""The paper-sized initial-state estimate, measured once: a Cuboid at r = 0.025 m (6144
particles) rendered from 20 views at 400 x 400 (``paper`` preset, one frame), then
``estimate_initial`` at the ``paper`` preset (128 cells, 3000 steps of 4096 rays).

    .venv/bin/python experiments/paper_initial_state.py [--out /tmp/paper-initial]

About 15 minutes on a 2-core CPU; not part of ``make bench``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_render import cuboid, cuboid_file  # noqa: E402 - the benchmark's scene
from liphys.presets import get_visual_preset
from liphys.render.video import generate_video
from liphys.stages.initial_state import compare_to_truth, estimate_initial

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/paper-initial"))
    out = ap.parse_args().out
    out.mkdir(parents=True, exist_ok=True)
    r = 0.025
    preset = get_visual_preset("paper", n_frames=1)
    t = time.perf_counter()
    video = generate_video(cuboid_file(out / "c.h5", r), out / "v", preset, progress=False)
    t_video = time.perf_counter() - t
    t = time.perf_counter()
    est = estimate_initial(video, preset, progress=False)
    t_est = time.perf_counter() - t
    report = {
        "video_seconds": round(t_video, 1),
        "estimate_seconds": round(t_est, 1),
        "stats": est.stats,
        "comparison": compare_to_truth(est.positions, cuboid(r), r),
    }
    print(json.dumps(report, indent=2))
