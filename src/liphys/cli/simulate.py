"""``liphys simulate``: a fluid (learned, trained or shipped) in a new scene."""

from __future__ import annotations

from pathlib import Path

from liphys.cli.options import visual_preset


def _simulate(args) -> int:
    from liphys.transfer import simulate

    out = simulate(
        args.model,
        args.out,
        body=args.body,
        container=args.container,
        frames=args.frames,
        scene=args.scene,
        scene_name=args.scene_name,
        given=args.given,
        seed=args.seed,
        scale=args.scale,
        viscosity=args.viscosity,
        density=args.density,
        sample=not args.latent_means,
        progress=not args.quiet,
    )
    print(f"wrote {out}; look at it with liphys show {out} --out PICTURE.png (or .gif)")
    if args.video is not None:
        from liphys.render.video import generate_video

        preset = visual_preset(args)
        generate_video(out, args.video, preset, split="rollout", workers=args.workers,
                       seed=args.seed, progress=not args.quiet)  # fmt: skip
        print(f"wrote {args.video}: the simulation rendered by the ground-truth renderer")
    return 0


def _parser_si(sub) -> None:
    si = sub.add_parser(
        "simulate", help="simulate a fluid (learned, trained or shipped) in a new scene"
    )
    si.add_argument("model", help="learned fluid folder, Stage A run, checkpoint or shipped name")
    si.add_argument("--body", default=None, help="bunny | sphere | dambreak | cuboid")
    si.add_argument(
        "--container",
        default="box",
        help="box | pillar | MESH.obj: a closed mesh the fluid lives inside (default box)",
    )
    si.add_argument("--scene", default=None, help="a particle file: start from its true frames")
    si.add_argument("--scene-name", default=None, help="which scene of --scene (default: first)")
    si.add_argument("--given", type=int, default=1, help="true frames given with --scene")
    si.add_argument("--frames", type=int, default=60, help="frames in all (default 60)")
    si.add_argument("--out", type=Path, required=True, help="output particle file (.h5)")
    si.add_argument("--scale", type=float, default=None, help="body scale (default random)")
    si.add_argument("--viscosity", type=float, default=float("nan"), help="for a Sys-ID model")
    si.add_argument("--density", type=float, default=float("nan"), help="for a Sys-ID model")
    si.add_argument("--latent-means", action="store_true", help="the prior's means, no sampling")
    si.add_argument("--video", type=Path, default=None, help="also render it into this folder")
    si.add_argument("--preset", default="small", help="the video's size (with --video)")
    si.add_argument("--workers", type=int, default=2, help="render processes (with --video)")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--quiet", action="store_true")
    si.set_defaults(func=_simulate)


def add_parsers(sub) -> None:
    """This module's command, on the top-level subparsers."""
    _parser_si(sub)
