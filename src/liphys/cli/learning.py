"""``liphys estimate-initial`` and ``learn``: from a video (or particles) to a fluid
(``liphys simulate``, in ``cli.simulate``, puts it in new scenes)."""

from __future__ import annotations

from pathlib import Path

from liphys.cli import options
from liphys.cli.options import add_fields, field_values, given, initial_out, visual_preset
from liphys.errors import ConfigError
from liphys.stages.configs import DEFAULT_SAMPLING, METHODS, PROPERTY_FITS, STOP_AFTER


def _estimate_initial(args) -> int:
    from liphys.data.video import VideoFolder
    from liphys.render.video import truth_path
    from liphys.stages.initial_state import estimate_initial, write_estimate

    video = VideoFolder(args.video)
    out = args.out or initial_out(args.video)
    est = estimate_initial(video, visual_preset(args), frame=args.frame, sampling=args.sampling,
                           seed=args.seed, progress=not args.quiet)  # fmt: skip
    truth = args.truth
    if truth is None and truth_path(args.video).is_file():
        truth = truth_path(args.video)
    report = write_estimate(est, video, out, truth=truth)
    s = report["estimate"]
    print(
        f"wrote {out}: {s['n_particles']} particles in {s['occupied_voxels']} voxels "
        f"({s['volume_m3']:.4f} m^3), {s['seconds']:.1f} s"
    )
    if "comparison" in report:
        c = report["comparison"]
        print(
            f"against {truth}: volume IoU {c['iou']:.3f}, estimated-to-true "
            f"{c['est_to_true_mm']:.1f} mm, true-to-estimated {c['true_to_est_mm']:.1f} mm"
        )
    return 0


def _common(args) -> dict:
    """What ``learn`` takes alike from a video and from a particle file."""
    return dict(preset=args.preset, frames=args.frames, gradients=args.gradients,
                seed=args.seed, progress=not args.quiet, method=args.method,
                **_stage_overrides(args))  # fmt: skip


def _learn_particles(args) -> int:
    from liphys.stages.learn import learn_particles

    for flag, value in (("--renderer", args.renderer), ("--container", args.container),
                        ("--initial", args.initial), ("--reuse", args.reuse),
                        ("--stop-after", args.stop_after), ("--loss", args.loss),
                        ("--fit-velocity", args.fit_velocity),
                        ("--bodies", args.bodies), ("--sampling", args.sampling)):  # fmt: skip
        if value is not None:
            raise ConfigError(
                f"{flag} is for learning from a video; {args.video} is a particle file, whose "
                "first frame, container and walls are its own"
            )
    fluid = learn_particles(args.video, args.simulator, args.out, scene=args.scene_name,
                            horizon=args.sysid_horizon, **_common(args))  # fmt: skip
    if args.method in PROPERTY_FITS:
        p = fluid["properties"]
        what = f"fitted viscosity {p['viscosity']:.4f} (density held at {p['density']:.0f})"
    else:
        stage = fluid.get("stage_c") or fluid.get(args.method)
        what = (
            f"particle error {1000 * stage['particle_before']:.1f} -> "
            f"{1000 * stage['particle_after']:.1f} mm"
        )
    print(
        f"wrote {args.out}: {fluid['n_particles']} particles of {fluid['request']['scene']}; "
        f"{what}; simulate it with liphys simulate {args.out} --body bunny --out OUT.h5"
    )
    return 0


def _learn(args) -> int:
    from liphys.stages.learn import is_particle_file, learn

    if is_particle_file(args.video):
        return _learn_particles(args)
    if args.renderer is None and args.reuse is not None:
        from liphys.stages.learn import reused_renderer

        args.renderer = reused_renderer(args.reuse)  # the one its warm-up started from
    if args.scene_name is not None:
        raise ConfigError("--scene-name picks a scene of a particle file; a video has one")
    if args.sysid_horizon is not None:
        raise ConfigError(f"--sysid-horizon fits a particle file in pieces of its true "
                          f"frames; {args.video} is a video")  # fmt: skip
    fluid = learn(
        args.video,
        args.simulator,
        args.renderer,
        args.out,
        container=args.container,
        recompute=args.recompute,
        reuse=args.reuse,
        initial=args.initial,
        stop_after=args.stop_after,
        loss=args.loss,
        fit_velocity=args.fit_velocity,
        sysid_fit=args.sysid_fit,
        bodies=args.bodies,
        sampling=args.sampling,
        **_common(args),
    )
    if "stopped_after" in fluid:
        what = f"{fluid['n_particles']} particles in the first frame"
        if "renderer" in fluid:
            what += f", renderer warmed up to {fluid['renderer'].get('psnr', float('nan')):.2f} dB"
        print(
            f"stopped after the {fluid['stopped_after']} stage in {args.out}: {what}; the same "
            f"command without --stop-after goes on from there, and --reuse {args.out} takes "
            "them into another fluid folder"
        )
        return 0
    if args.method == "no_stage_b":
        what = _moved(fluid["stage_c"])
    elif args.method == "ours":
        c = fluid["stage_c"]
        what = (
            f"Stage B {_moved(fluid['stage_b'])}, Stage C {_moved(c)}, KL {c['kl_before']:.4f}"
            f" -> {c['kl_after']:.4f}"
        )
    else:
        what = _moved(fluid[args.method])
        if "properties" in fluid:
            p = fluid["properties"]
            what += f"; fitted viscosity {p['viscosity']:.4f}, density {p['density']:.0f}"
    for b in fluid.get("bodies", {}).get("per_body", []):
        nu = b.get("viscosity_read_prior")
        what += f"; body {b['body']}: {b['particles']} particles" + (
            f", reads nu {nu:.4f}" if nu is not None else ""
        )
    print(
        f"wrote {args.out}: {fluid['n_particles']} particles; {what}; simulate it with "
        f"liphys simulate {args.out} --body bunny --out OUT.h5"
    )
    return 0


def _moved(metrics: dict) -> str:
    """``NAME a -> b`` of a stage's observation loss (photometric, silhouette or their
    weighted sum, ``loss``) before and after it."""
    name = next(k[: -len("_before")] for k in metrics if k.endswith("_before") and k != "kl_before")
    return f"{name} {metrics[name + '_before']:.5f} -> {metrics[name + '_after']:.5f}"


def _parser_es(sub) -> None:
    es = sub.add_parser(
        "estimate-initial", help="the first frame's particles from a video's images"
    )
    es.add_argument("video", type=Path, help="video folder")
    es.add_argument("--out", type=Path, default=None, help="output folder (default VIDEO.initial)")
    es.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    es.add_argument("--frame", type=int, default=0)
    options.sampling_arg(es, DEFAULT_SAMPLING)
    es.add_argument(
        "--truth", type=Path, default=None, help="true particles to compare with (reporting only)"
    )
    es.add_argument("--seed", type=int, default=0)
    es.add_argument("--quiet", action="store_true")
    es.set_defaults(func=_estimate_initial)


B_FIELDS = [
    "iterations",
    "lr",
    "rays_per_frame",
    "init_std",
    "silhouette_size",
    "latent_search",
    "viscosity_headroom",
    "latent_init",
    "frames_per_step",
    "refresh_every",
]
"""The ``StageBConfig`` fields ``learn`` takes as ``--b-*`` flags..."""
C_FIELDS = ["iterations", "lr", "rays_per_frame", "beta"]
"""...the ``StageCConfig`` ones as ``--c-*``..."""
SHARED_FIELDS = ["gradients", "recompute", "loss", "fit_velocity"]
"""...and the ``StageBConfig`` ones under their own names (``loss`` applies to every stage)."""


def _stage_fields(le) -> None:
    from liphys.stages.configs import (
        GRADIENTS,
        LATENT_INITS,
        LEARN_PRESETS,
        StageBConfig,
        StageCConfig,
    )

    b = {name: lp.stage_b for name, lp in LEARN_PRESETS.items()}
    c = {name: lp.stage_c for name, lp in LEARN_PRESETS.items()}
    add_fields(le, StageBConfig, SHARED_FIELDS, presets=b, choices={"gradients": GRADIENTS},
               metavars={"loss": "NAME=W,..."})  # fmt: skip
    meta = {"iterations": "N", "lr": "LR", "rays_per_frame": "N", "init_std": "S",
            "silhouette_size": "PX", "beta": "BETA", "frames_per_step": "K",
            "refresh_every": "R", "viscosity_headroom": "X"}  # fmt: skip
    add_fields(le, StageBConfig, B_FIELDS, presets=b, prefix="b", metavars=meta,
               choices={"latent_init": LATENT_INITS})  # fmt: skip
    add_fields(le, StageCConfig, C_FIELDS, presets=c, prefix="c", metavars=meta)


def _stage_overrides(args) -> dict:
    """``learn``'s ``stage_b`` and ``stage_c`` overrides from the ``--b-*``/``--c-*`` flags."""
    return {
        "stage_b": given(field_values(args, B_FIELDS, "b")),
        "stage_c": given(field_values(args, C_FIELDS, "c")),
    }


def _parser_le(sub) -> None:
    le = sub.add_parser(
        "learn",
        help="learn a fluid from its multi-view video: initial state, renderer warm-up, "
        "Stage B, Stage C (resumable)",
    )
    le.add_argument(
        "video",
        type=Path,
        help="video folder (transforms.json and images), or a particle file (.h5) whose scene "
        "is observed particle by particle instead",
    )
    le.add_argument(
        "--simulator",
        required=True,
        help="Stage A model: run, checkpoint or name (for --method pacnerf: the model whose "
        "particle radius and frame time the MPM takes)",
    )
    le.add_argument(
        "--renderer", default=None, help="renderer run folder (a video's photometric loss needs it)"
    )
    le.add_argument(
        "--scene-name", default=None, help="which scene of a particle file (default: its only one)"
    )
    le.add_argument("--out", type=Path, required=True, help="the fluid folder (created)")
    le.add_argument(
        "--container", default=None, help="box | pillar | MESH.obj (default: scene.json's)"
    )
    le.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    le.add_argument("--frames", type=int, default=None, help="video frames to observe (preset: 50)")
    _stage_fields(le)
    _method_args(le)
    le.add_argument("--seed", type=int, default=0)
    le.add_argument("--quiet", action="store_true")
    le.set_defaults(func=_learn)


def _method_args(le) -> None:
    le.add_argument(
        "--method", choices=METHODS,
        default="ours",
        help="ours (Stages B and C, default); no_stage_b (Stage C on the photometric error "
        "alone); baselines: neurofluid (fine-tune all of the transition), sysid (fit a "
        "Sys-ID model's viscosity and density), pacnerf (fit the viscosity of a "
        "differentiable MLS-MPM at --simulator's particle radius, as PAC-NeRF)",
    )  # fmt: skip
    le.add_argument(
        "--initial", type=Path, default=None,
        help="a particle file whose first frame replaces the estimate (Ours†: the truth)",
    )  # fmt: skip
    options.sampling_arg(le, None)
    le.add_argument(
        "--reuse", type=Path, default=None,
        help="take the first frame and warmed-up renderer of this fluid folder (same video)",
    )  # fmt: skip
    le.add_argument(
        "--stop-after", choices=STOP_AFTER, default=None,
        help="end after the first frame or the renderer warm-up (to --reuse them elsewhere)",
    )  # fmt: skip
    le.add_argument(
        "--sysid-fit", choices=("search", "gradient"), default="search",
        help="--method sysid or pacnerf from a video: search (a bracketing search of nu on the "
        "observation loss, rollouts without gradients; default: it ranked the five "
        "identify videos right, see docs/RESULTS.md) or gradient (Adam on log nu, log rho "
        "through the rollout)",
    )  # fmt: skip
    le.add_argument("--sysid-horizon", type=int, default=None, metavar="H", help="--method sysid "
                    "or pacnerf from a particle file: fit nu in pieces of H frames, each rolled "
                    "out from the true frames before it (multiple shooting; default 10 for sysid"
                    ", 0 for pacnerf); 0: one rollout from the first frame")  # fmt: skip
    le.add_argument(
        "--bodies", type=int, default=None,
        help="fluid bodies in the video (Section 5.3; default: scene.json's \"bodies\", else "
        "1): with 2, the first frame's particles are split into its two connected bodies "
        "(numbered from the highest down) and Stage C adapts one prior learner to each, "
        "sharing the transition (--method ours or no_stage_b)",
    )  # fmt: skip


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_es(sub)
    _parser_le(sub)
