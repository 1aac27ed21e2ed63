"""``liphys generate``: ground-truth particle datasets, evaluation sets, response sets and
videos."""

from __future__ import annotations

import argparse
from pathlib import Path

from liphys.cli.options import add_fields, field_values, visual_preset
from liphys.errors import ConfigError


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created; resumable)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the recipe (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="scenes simulated in parallel, one process each (default 2)",
    )
    p.add_argument("--radius", type=float, default=None, help="override the particle radius, m")
    p.add_argument("--frames", type=int, default=None, help="override frames per scene")
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="solver cache folder (default: $LIPHYS_CACHE or ~/.cache/liphys)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _generate(args) -> int:
    from liphys.generate import eval_set_specs, generate, particle_dataset_specs, response_specs
    from liphys.presets import get_preset

    if args.what == "response":
        preset = get_preset(args.preset, particle_radius=args.radius)
        specs = response_specs(preset, args.seed, starts=args.starts, frames=args.frames)
    elif args.what == "particles":
        fields = field_values(args, PARTICLE_FIELDS, flags=PARTICLE_FLAGS)
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        preset = get_preset(args.preset, particle_radius=args.radius, n_frames=args.frames,
                            **fields)  # fmt: skip
        specs = particle_dataset_specs(preset, args.seed, two_fluids=args.two_fluids)
    else:
        preset = get_preset(args.preset, particle_radius=args.radius, eval_frames=args.frames,
                            **field_values(args, ["eval_per_set"], flags=PER_SET))  # fmt: skip
        specs = eval_set_specs(preset, args.seed, two_fluids=not args.no_two_fluids)
    summary = generate(
        args.out,
        args.what,
        args.preset,
        preset,
        specs,
        args.seed,
        workers=args.workers,
        cache_dir=args.cache,
        progress=not args.quiet,
    )
    print(summary.table())
    if getattr(args, "report", False):
        print()
        _report(preset, args)
    return 1 if summary.scenes_failed else 0


def _report(preset, args, frames: int | None = None) -> None:
    from liphys.generate import sensitivity_report

    _, text = sensitivity_report(
        preset, out=args.out, frames=frames, cache_dir=args.cache, workers=args.workers
    )
    print(text)


def _sensitivity(args) -> int:
    from liphys.presets import get_preset

    _report(get_preset(args.preset, particle_radius=args.radius), args, frames=args.frames)
    return 0


def _generate_video(args) -> int:
    from liphys.render.video import generate_video, truth_path

    video = generate_video(
        args.data,
        args.out,
        visual_preset(args),
        scene=args.scene,
        split=args.split,
        material=args.material,
        variant=args.variant,
        workers=args.workers,
        seed=args.seed,
        progress=not args.quiet,
        exact_frames=args.frames is not None,
    )
    n = sum(len(f) for f in video.frames)
    asked = visual_preset(args).n_frames
    short = f" (all the scene has; the preset renders {asked})" if video.n_frames < asked else ""
    print(
        f"wrote {args.out}: {video.n_frames} frames{short} x {len(video.frames[0])} views "
        f"({n} images, {video.size[0]}x{video.size[1]}); true particles in "
        f"{truth_path(args.out)}"
    )
    return 0


def _parser_gen(sub) -> None:
    gen = sub.add_parser(
        "generate", help="ground truth: SPlisHSPlasH datasets and Mitsuba multi-view videos"
    )
    gsub = gen.add_subparsers(dest="what", required=True)
    _parser_gp(gsub)
    _parser_ge(gsub)
    _parser_gr(gsub)
    _parser_gi(gsub)
    _parser_gs(gsub)
    _parser_gv(gsub)


PARTICLE_FIELDS = ["n_train", "n_test", "viscosity_range", "density_range"]
"""The ``GeneratePreset`` fields ``generate particles`` takes as flags, named by
``PARTICLE_FLAGS``."""
PARTICLE_FLAGS = {"n_train": "train", "n_test": "test", "viscosity_range": "viscosity",
                  "density_range": "density"}  # fmt: skip


PER_SET = {"eval_per_set": "per_set"}
"""``generate eval-sets --per-set``: ``GeneratePreset.eval_per_set``."""


def _parser_gp(gsub) -> None:
    from liphys.presets import PRESETS, GeneratePreset

    gp = gsub.add_parser("particles", help="the particle dataset (train and test splits)")
    _add_common(gp)
    low_high = {"viscosity_range": ("LOW", "HIGH"), "density_range": ("LOW", "HIGH"),
                "n_train": "N", "n_test": "N"}  # fmt: skip
    add_fields(gp, GeneratePreset, PARTICLE_FIELDS, presets=PRESETS, flags=PARTICLE_FLAGS,
               metavars=low_high)  # fmt: skip
    gp.add_argument(
        "--two-fluids",
        type=float,
        default=0.0,
        metavar="F",
        help="share of scenes (0-1) with two bodies of different random fluids, so that "
        "density acts and each particle's properties matter (default 0: one fluid a scene, "
        "as the paper)",
    )
    gp.add_argument(
        "--report",
        action="store_true",
        help="also measure how much viscosity and density move the trajectories",
    )
    gp.set_defaults(func=_generate)


def _parser_ge(gsub) -> None:
    from liphys.presets import PRESETS, GeneratePreset

    ge = gsub.add_parser("eval-sets", help="the evaluation sets of Appendix C.3 and Section 5.3")
    _add_common(ge)
    add_fields(ge, GeneratePreset, ["eval_per_set"], presets=PRESETS, flags=PER_SET,
               metavars={"eval_per_set": "N"})  # fmt: skip
    ge.add_argument("--no-two-fluids", action="store_true", help="skip the two-fluid sets")
    ge.add_argument("--report", action="store_true", help="also run the sensitivity report")
    ge.set_defaults(func=_generate)


def _parser_gr(gsub) -> None:
    gr = gsub.add_parser(
        "response",
        help="the response set: starts simulated at six viscosities, and at each once more "
        "from a start moved by 0.5 mm (evaluate response reads it)",
    )
    _add_common(gr)
    gr.add_argument(
        "--starts", type=int, default=12, help="starts, each run at every viscosity (default 12)"
    )
    gr.set_defaults(func=_generate)


def _generate_identify(args) -> int:
    from liphys.generate import generate
    from liphys.generate.recipes import identify_specs
    from liphys.presets import get_preset
    from liphys.render.video import generate_video

    preset = get_preset(args.preset, particle_radius=args.radius)
    specs = identify_specs(preset, args.seed, per_set=args.per_set, frames=args.frames)
    observed = [k for k in specs if k.startswith(("cuboid_", "thrown_"))]
    videos = observed if args.videos == ["all"] else [] if args.videos == ["none"] else args.videos
    unknown = [v for v in videos if v not in observed]
    if unknown:
        raise ConfigError(
            f"--videos {' '.join(unknown)}: no such observed scene; choose from "
            f"{', '.join(observed)}, all or none"
        )
    out = Path(args.out)
    summary = generate(out / "particles", "identify", args.preset, preset, specs, args.seed,
                       workers=args.workers, cache_dir=args.cache,
                       progress=not args.quiet)  # fmt: skip
    print(summary.table())
    if summary.scenes_failed:
        return 1
    rig = visual_preset(args)
    for i, split in enumerate(videos):  # resumable: a finished video is kept as it is
        video = generate_video(out / "particles", out / "videos" / split, rig, split=split,
                               workers=args.workers, seed=args.seed,
                               progress=not args.quiet)  # fmt: skip
        print(f"video {i + 1}/{len(videos)}: {out / 'videos' / split}, {video.n_frames} frames")
    print(
        f"wrote {out}: {len(specs)} splits in {out / 'particles'} and {len(videos)} videos in "
        f"{out / 'videos'}; learn each video, then liphys evaluate identify FLUID... --data {out}"
    )
    return 0


def _parser_gi(gsub) -> None:
    gi = gsub.add_parser(
        "identify",
        help="the identification benchmark from video (issue 25): Cuboid and thrown-Sphere "
        "videos of five fluids and the paper's three, and scenes to run each learned fluid in",
    )
    _add_common(gi)
    gi.add_argument(
        "--per-set", type=int, default=10,
        help="geometry and boundary scenes per viscosity (default 10)",
    )  # fmt: skip
    gi.add_argument(
        "--videos", nargs="+", default=["all"], metavar="SPLIT",
        help="observed scenes to render (default all: cuboid_nu* thrown_nu* cuboid_rho*); "
        "none: the particles only",
    )  # fmt: skip
    gi.add_argument("--views", type=int, default=None, help="override cameras")
    gi.add_argument("--size", type=int, default=None, help="override image width and height")
    gi.add_argument("--spp", type=int, default=None, help="override samples per pixel")
    gi.set_defaults(func=_generate_identify)


def _parser_gs(gsub) -> None:
    gs = gsub.add_parser("sensitivity", help="how much each hidden property moves trajectories")
    _add_common(gs)
    gs.set_defaults(func=_sensitivity)


def _parser_gv(gsub) -> None:
    gv = gsub.add_parser(
        "video", help="a multi-view video of one scene (splashsurf + Mitsuba), resumable"
    )
    gv.add_argument("--data", type=Path, required=True, help="dataset folder or split file")
    gv.add_argument("--scene", default=None, help="scene name (default: the first)")
    gv.add_argument("--split", default="test", help="split of a dataset folder (default test)")
    gv.add_argument("--out", type=Path, required=True, help="video folder to write")
    gv.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    gv.add_argument("--frames", type=int, default=None, help="override frames")
    gv.add_argument("--views", type=int, default=None, help="override cameras")
    gv.add_argument("--size", type=int, default=None, help="override image width and height")
    gv.add_argument("--spp", type=int, default=None, help="override samples per pixel")
    gv.add_argument("--material", default="dyed", help="dyed (default) | dielectric")
    gv.add_argument(
        "--variant",
        default="auto",
        help="Mitsuba variant: auto (llvm_ad_rgb when LLVM 19 is installed) | scalar_rgb | "
        "llvm_ad_rgb",
    )
    gv.add_argument("--workers", type=int, default=2, help="frames rendered in parallel")
    gv.add_argument("--seed", type=int, default=0, help="camera rig and sampler seed")
    gv.add_argument("--quiet", action="store_true")
    gv.set_defaults(func=_generate_video)


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_gen(sub)
