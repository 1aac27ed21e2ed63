"""``liphys show``, ``plot``, ``info`` and ``demo``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liphys.errors import ConfigError


def _show(args) -> int:
    if (Path(args.path) / "transforms.json").is_file():
        return _show_video(args)
    from liphys.viz import load_scenes, show_animation, show_picture

    recs = load_scenes(args.path, split=args.split, scenes=args.scene or None, limit=args.limit)
    out = args.out or (Path(args.path) if Path(args.path).is_dir() else Path(args.path).parent)
    if out.suffix == "":
        out = out / ("preview.gif" if args.animate else "preview.png")
    if args.truth is not None:
        from liphys.viz import show_comparison

        truth = load_scenes(args.truth, scenes=[r.name for r in recs])
        show_comparison(truth, recs, out, n_cols=args.columns)
    elif out.suffix.lower() in (".gif",):
        show_animation(recs[0], out)
    else:
        show_picture(recs, out, n_cols=args.columns)
    print(f"wrote {out}")
    return 0


def _plot(args) -> int:
    from liphys.viz import plot_training

    print(f"wrote {plot_training(args.runs, args.out, smooth=args.smooth)}")
    return 0


def _info(args) -> int:
    from liphys.data import ParticleFile
    from liphys.viz import split_files

    if (Path(args.path) / "transforms.json").is_file():
        from liphys.data.video import VideoFolder

        v = VideoFolder(args.path)
        lo, hi = v.bounds
        print(
            f"{v.path.name}: video, {v.n_frames} frames x {len(v.frames[0])} views of "
            f"{v.size[0]}x{v.size[1]}; particle radius {v.radius} m; bounds "
            f"{np.round(lo, 3).tolist()} - {np.round(hi, 3).tolist()}; fps {v.fps}"
        )
        return 0

    def span(values, unit, fmt="{:g}"):
        lo, hi = min(values), max(values)
        return (
            f"{fmt.format(lo)} {unit}" if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)} {unit}"
        )

    for f in split_files(args.path):
        with ParticleFile(f) as pf:
            groups = [pf.group(s) for s in pf.scenes]
            n = [int(g["positions"].shape[1]) for g in groups]
            t = [int(g["positions"].shape[0]) for g in groups]
            r = [float(g.attrs["particle_radius"]) for g in groups]
            dt = [float(g.attrs["dt"]) for g in groups if "dt" in g.attrs]
            if n:
                rng = (
                    f"{span(n, 'particles')}, {span(t, 'frames')}; particle radius "
                    f"{span(r, 'm')}" + (f", dt {span(dt, 's')}" if dt else "")
                )
            else:
                rng = "empty"
            print(f"{f.name}: {len(pf.scenes)} scenes ({rng}), {len(pf.failed)} failed")
            for s in pf.failed:
                print(f"  failed {s}: {pf.failure(s).get('error')}")
    return 0


def _demo(args) -> int:
    from liphys.demo import run_demo, summary_lines

    result = run_demo(
        args.out,
        preset=args.preset,
        simulator=args.simulator,
        baseline=args.baseline,
        renderer=args.renderer,
        seed=args.seed,
        workers=args.workers,
        cache=args.cache,
        progress=not args.quiet,
        loss=args.loss,
    )
    for line in summary_lines(result):
        print(line)
    return 0


def _show_video(args) -> int:
    import torch

    from liphys.data.video import VideoFolder
    from liphys.render.video import truth_path
    from liphys.stages.renderer import FrameRays, load_renderer, read_particles, render_view
    from liphys.viz import show_video

    video = VideoFolder(args.path)
    out = args.out or Path(args.path).with_name(Path(args.path).name + ".png")
    if args.animate or Path(out).suffix.lower() == ".gif":
        from liphys.viz import animate_video

        print(f"wrote {animate_video(video, Path(out).with_suffix('.gif'), args.views).resolve()}")
        return 0
    particles = None
    label = "particles"
    if args.particles is not None:
        particles = read_particles(args.particles)
        label = Path(args.particles).name
    elif truth_path(args.path).is_file():
        particles = read_particles(truth_path(args.path))
        label = "true particles"
    if particles is not None:
        particles = particles[min(args.frame, len(particles) - 1)]
    renders = None
    if args.renderer is not None:
        if particles is None:
            raise ConfigError("a renderer needs particles: pass --particles P.h5")
        model = load_renderer(args.renderer)
        fr = FrameRays(video, args.frame, "cpu")
        x = torch.from_numpy(particles).float()
        bg = torch.from_numpy(video.background)
        renders = [render_view(model, fr, v, x, bg) for v in range(min(args.views, len(fr.views)))]
    show_video(video, out, args.frame, args.views, renders, "PhysNeRF", particles, label)
    print(f"wrote {Path(out).resolve()}")
    return 0


def _parser_sh(sub) -> None:
    sh = sub.add_parser(
        "show", help="a picture (.png) or animation (.gif) of scenes, or of a video folder"
    )
    sh.add_argument("path", type=Path, help="dataset folder, split file or video folder")
    sh.add_argument("--out", type=Path, default=None, help="output .png or .gif")
    sh.add_argument("--split", default=None, help="split name (file stem), e.g. train")
    sh.add_argument("--scene", action="append", help="scene name (repeatable)")
    sh.add_argument("--limit", type=int, default=4, help="scenes in the picture (default 4)")
    sh.add_argument("--columns", type=int, default=5, help="frames per scene (default 5)")
    sh.add_argument(
        "--animate", action="store_true", help="write a GIF (first scene, or a video's views)"
    )
    sh.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="ground truth (test split) to show under rollouts of liphys evaluate",
    )
    sh.add_argument("--renderer", type=Path, default=None, help="video: PhysNeRF run to render")
    sh.add_argument("--particles", type=Path, default=None, help="video: particles to show")
    sh.add_argument("--frame", type=int, default=0, help="video: frame (default 0)")
    sh.add_argument("--views", type=int, default=4, help="video: views shown (default 4)")
    sh.set_defaults(func=_show)


def _parser_pl(sub) -> None:
    pl = sub.add_parser("plot", help="training curves of run folders (log.csv)")
    pl.add_argument("runs", type=Path, nargs="+")
    pl.add_argument("--out", type=Path, required=True, help="output .png")
    pl.add_argument("--smooth", type=int, default=50, help="running-mean window (default 50)")
    pl.set_defaults(func=_plot)


def _parser_inf(sub) -> None:
    inf = sub.add_parser("info", help="summarise a dataset folder or split file")
    inf.add_argument("path", type=Path)
    inf.set_defaults(func=_info)


def _parser_de(sub) -> None:
    de = sub.add_parser(
        "demo",
        help="the whole method on one fluid: a Cuboid video, learn, simulate a Bunny in the "
        "pillar box, compare with CConv and the truth (about 5 minutes on 2 CPU cores)",
    )
    de.add_argument("--out", type=Path, default=Path("runs/demo"))
    de.add_argument("--preset", default="demo", help="demo (default) | tiny | small")
    de.add_argument(
        "--simulator",
        default=None,
        help="the probabilistic simulator learned into (default: small-probabilistic-log; at "
        "--preset tiny one trained on the way)",
    )
    de.add_argument(
        "--baseline",
        default=None,
        help="the simulator compared with, run without the video (default: small-cconv; at "
        "--preset tiny one trained on the way)",
    )
    de.add_argument(
        "--renderer",
        default=None,
        help="the renderer fine-tuned on the video's first frame, for a --loss with "
        "photometric in it (default: small-renderer; at --preset tiny one trained on the way)",
    )
    de.add_argument(
        "--loss", default=None, metavar="NAME=W,...",
        help="learn's observation losses (default: learn's, geometry=1,silhouette=1)",
    )  # fmt: skip
    de.add_argument("--seed", type=int, default=0)
    de.add_argument("--workers", type=int, default=2)
    de.add_argument("--cache", type=Path, default=None)
    de.add_argument("--quiet", action="store_true")
    de.set_defaults(func=_demo)


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_sh(sub)
    _parser_pl(sub)
    _parser_inf(sub)
    _parser_de(sub)
