"""The ``liphys`` command line: a thin shell over library functions."""

from __future__ import annotations

import argparse
import errno
import os
import re
import signal
import sys
import threading
import warnings
from pathlib import Path

import numpy as np

from liphys.errors import ConfigError, LiphysError, LiphysWarning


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
        preset = get_preset(
            args.preset,
            particle_radius=args.radius,
            n_frames=args.frames,
            n_train=args.train,
            n_test=args.test,
            viscosity_range=tuple(args.viscosity) if args.viscosity else None,
            density_range=tuple(args.density) if args.density else None,
        )
        specs = particle_dataset_specs(preset, args.seed, two_fluids=args.two_fluids)
    else:
        preset = get_preset(
            args.preset,
            particle_radius=args.radius,
            eval_frames=args.frames,
            eval_per_set=args.per_set,
        )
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


def _convert_checkpoint(args) -> int:
    from liphys.store.checkpoint import convert_checkpoint

    print(f"wrote {convert_checkpoint(args.checkpoint, args.out, trust=args.trust)}")
    return 0


def _models(args) -> int:
    from liphys.pretrained import models_markdown, shipped_models

    if args.markdown:
        print(models_markdown(), end="")
        return 0

    for name, e in shipped_models().items():
        i = e.info
        print(f"{name}: {e.kind}, particle radius {e.particle_radius:g} m ({e.file})")
        print(f"    {e.description}")
        if "source" in i:
            print(f"    source: {i['source']}")
        if "command" in i:
            print(f"    trained by: {i['command']}")
        ds = i.get("dataset")
        if ds:
            print(
                f"    dataset: recipe {ds['recipe_hash']}, {ds['file']} {ds['bytes']} bytes, "
                f"sha256 {ds['sha256'][:16]}..."
            )
        if "iterations" in i:
            wall = i.get("wall_s")
            w = f", {wall / 60:.0f} min of training" if wall else ""
            print(f"    {i['iterations']} iterations{w}")
        if i.get("psnr") is not None:
            print(f"    held-out PSNR {i['psnr']:.2f} dB on its training videos' last views")
        t = i.get("table2")
        if t:
            print(
                f"    Table 2 ({t.get('scenes', '?')} test scenes): d_t+1 {t['d1']:.2f} mm, "
                f"d_t+2 {t['d2']:.2f} mm, d-bar {t['dbar']:.1f} mm, escaped {t['escaped']:.1f} %"
            )
        rs = i.get("response")
        if rs:
            line = (
                f"    response set ({rs.get('starts', '?')} starts): one-to-one error at the true "
                f"nu {rs['error_mm']:.0f} mm = {rs['error_over_neighbour']:.2f}x the truth's "
                f"neighbouring-nu spread; response ratio {rs['response_ratio']:.2f}"
            )
            if rs.get("within_1.3x") is not None:
                line += (
                    f"; nu identified from particles within 1.3x for "
                    f"{100 * rs['within_1.3x']:.0f} %, Spearman >= {rs['spearman_min']:.2f}"
                )
            print(line)
        pr = i.get("probe")
        if pr:
            control = (
                f" (untrained control: {pr['untrained_r2']:.3f}, {pr['untrained_spearman']:.3f})"
                if "untrained_r2" in pr
                else ""
            )
            print(
                f"    viscosity probe: R^2 {pr['r2']:.3f}, Spearman {pr['spearman']:.3f}{control}"
            )
            if "prior_r2" in pr:
                print(f"    ... on the prior chain: R^2 {pr['prior_r2']:.3f}")
            if "untrained_r2_range" in pr:
                lo, hi = pr["untrained_r2_range"]
                line = f"    untrained controls ({pr.get('untrained_seeds', '?')} seeds): "
                line += f"R^2 {lo:.3f} to {hi:.3f}"
                if pr["r2"] <= hi:
                    line += ": the probe does not show a learned viscosity"
                print(line)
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
    )
    for line in summary_lines(result):
        print(line)
    return 0


def _train(args) -> int:
    from liphys.stages import make_config, resume, start_or_resume

    if args.resume is not None:
        last = resume(args.resume, iterations=args.iterations, progress=not args.quiet)
    else:
        if args.data is None or args.out is None:
            raise ConfigError("give --data DATASET and --out RUN (or --resume RUN)")
        config = make_config(
            args.data,
            kind=args.model,
            preset=args.preset,
            window=None if args.window is None else tuple(args.window),
            seed=args.seed,
            device=args.device,
            iterations=args.iterations,
            batch_size=args.batch_size,
            lr=args.lr,
            beta=args.beta,
            kl_floor=args.kl_floor,
            burn_in=args.burn_in,
            init=None if args.init is None else ("" if args.init == "none" else args.init),
            noise=args.noise,
            rotate=args.rotate,
            position_grad=args.position_grad,
            integrator=args.integrator,
            transition=args.transition,
            conserve_momentum=args.conserve_momentum,
            velocity_input=args.velocity_input,
            latent_std=args.latent_std,
            latent_lr=args.latent_lr,
            max_start=args.max_start,
            freeze_transition=args.freeze_transition,
        )
        last = start_or_resume(args.out, config, progress=not args.quiet)
    print(f"wrote {last}")
    return 0


def _evaluate(args) -> int:
    from liphys.eval import evaluate_runs

    _, md = evaluate_runs(
        args.runs,
        data=args.data,
        preset=args.preset,
        out=args.out,
        constant_velocity=not args.no_constant_velocity,
        latent_means=args.latent_means,
        clamped=args.clamped,
        device=args.device,
        keep_rollouts=args.rollouts,
        progress=not args.quiet,
        scenes=args.scenes,
        samples=args.samples,
        rollout_steps=args.steps,
        workers=args.workers,
    )
    print(md, end="")
    print(f"wrote {args.out / 'table2.md'}, table2.csv, table2.json and rollouts/")
    return 0


def _evaluate_transfer(args) -> int:
    from liphys.eval.transfer import evaluate_transfer, table_markdown

    fluids = {}
    for item in args.fluid:
        tag, sep, path = item.partition("=")
        if not sep or not tag or not path:
            raise ConfigError(f"--fluid {item!r}: write PROPS=FLUID, e.g. rho1000_nu0.08=FLUID")
        fluids[tag] = Path(path)
    also: dict[str, dict[str, Path]] = {}
    for item in args.also or []:
        label, sep, rest = item.rpartition(":")
        tag, sep2, path = rest.partition("=")
        if not (sep and sep2 and label and tag and path):
            raise ConfigError(f"--also {item!r}: write LABEL:PROPS=FLUID")
        also.setdefault(label, {})[tag] = Path(path)
    tables = evaluate_transfer(
        fluids,
        args.eval,
        args.out,
        baselines=tuple(args.baseline or ["small-cconv"]),
        samples=args.samples,
        scenes=args.scenes,
        future_given=args.future_given,
        unadapted=not args.no_unadapted,
        workers=args.workers,
        progress=not args.quiet,
        also=also,
    )
    for name, rows in tables.items():
        print(f"{name}:\n{table_markdown(rows)}")
    print(f"wrote {args.out}/table3.md, table4.md (and .csv, .json), one folder per set")
    return 0


def _sweep(args) -> int:
    from liphys.data.files import write_json_atomic
    from liphys.stages.learn import sysid_sweep

    res = sysid_sweep(
        args.fluid, args.simulator, args.viscosity, args.density, args.rays, not args.quiet
    )
    for r in res["rows"]:
        print(f"viscosity {r['viscosity']:.4g}: photometric {r['photometric']:.6f}")
    print(f"best: viscosity {res['best_viscosity']:.4g}")
    if args.out:
        write_json_atomic(args.out, res)
    return 0


def _evaluate_response(args) -> int:
    from liphys.data.files import write_bytes_atomic, write_json_atomic
    from liphys.eval.response import (
        evaluate_response,
        learned_markdown,
        learned_report,
        response_markdown,
    )
    from liphys.stages import load_simulator
    from liphys.viz import response_figure

    models = []
    for name in args.models:
        model, _ = load_simulator(name, args.device)
        models.append((str(name), model.eval()))
    if args.learn and args.out is None:
        raise ConfigError("--learn keeps the fluids it learns under --out; give --out")
    report = evaluate_response(
        models, args.data, args.given, identify=not args.no_identify, progress=not args.quiet,
        identify_by=tuple(args.identify_by or ["particles"]), identify_starts=args.identify_starts,
    )  # fmt: skip
    md = response_markdown(report)
    for name, model in models if args.learn else ():
        if not model.probabilistic:
            continue
        folder = args.out / "learned" / re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_")
        rep = learned_report(
            name, args.data, folder, args.learn, args.learn_frames, args.given,
            preset=args.preset, progress=not args.quiet,
        )  # fmt: skip
        report["models"][name]["learned"] = rep
        md += "\n" + learned_markdown(rep)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.out / "response.json", report)
        write_bytes_atomic(args.out / "response.md", md.encode())
        write_bytes_atomic(args.out / "response.png", response_figure(report))
        md += f"\nwrote {args.out}/response.json, response.md and response.png\n"
    print(md, end="")
    return 0


def _probe(args) -> int:
    from liphys.data.files import write_json_atomic
    from liphys.eval.probe import viscosity_probe
    from liphys.stages import load_simulator

    def untrained(config, seed):  # the same architecture with fresh weights
        import torch

        from liphys.models import build_simulator

        torch.manual_seed(seed)
        return build_simulator(config).eval()

    model, meta = load_simulator(args.run)
    if args.untrained:
        model = untrained(model.config, args.seed)
    data = args.data
    if data is None:
        tc = meta.get("train_config") or {}
        if not tc.get("data"):
            raise ConfigError("give --data: the model does not say which dataset it saw")
        data = Path(tc["data"][0]).parent
    res = viscosity_probe(
        model, data, args.train_scenes, args.test_scenes, args.frames, not args.quiet, args.chain
    )
    res["model"] = str(args.run) + (" (untrained control)" if args.untrained else "")
    print(
        f"viscosity probe of {res['model']} ({args.chain}): R^2 {res['r2']:.3f}, "
        f"Spearman {res['spearman']:.3f} "
        f"on {_fluids(res, 'test')} (fit on {_fluids(res, 'train')}, "
        f"{res['frames']} frames each)"
    )
    if args.controls:
        res["controls"] = []
        for seed in range(args.seed, args.seed + args.controls):
            fresh = untrained(model.config, seed)
            c = viscosity_probe(
                fresh, data, args.train_scenes, args.test_scenes, args.frames, False, args.chain
            )
            res["controls"].append({"seed": seed, "r2": c["r2"], "spearman": c["spearman"]})
        r2s = [c["r2"] for c in res["controls"]]
        print(
            f"  untrained controls ({args.controls} seeds from {args.seed}): R^2 "
            f"{min(r2s):.3f} to {max(r2s):.3f}, mean {sum(r2s) / len(r2s):.3f}"
        )
    if args.fluid:
        from liphys.eval.probe import fluid_viscosities

        res["fluids"] = fluid_viscosities(res["coef"], args.fluid)
        for r in res["fluids"]:
            got = ", ".join(f"{k} {r[k]:.4f}" for k in ("stage_b", "stage_c") if k in r)
            print(f"  {r['fluid']}: probe viscosity {got}")
    if args.out is not None:
        write_json_atomic(args.out, res)
    return 0


def _fluids(res: dict, split: str) -> str:
    """What a probe read: '60 test scenes', or '120 fluids of 60 test scenes'."""
    scenes, fluids = res[f"{split}_scenes"], res[f"{split}_fluids"]
    where = f"{scenes} {'training' if split == 'train' else 'test'} scenes"
    return where if fluids == scenes else f"{fluids} fluids of {where}"


def _evaluate_renderer(args) -> int:
    from liphys.stages.renderer import evaluate_renderer

    m = evaluate_renderer(args.run, args.video, args.particles, args.frame, args.view, args.device)
    per = ", ".join(f"{p:.2f}" for p in m["per_view"])
    print(
        f"PSNR {m['psnr']:.2f} dB over views {m['views']} ({per}) from {m['n_particles']} "
        f"particles of {args.particles}"
    )
    return 0


def _visual_preset(args):
    from liphys.presets import get_visual_preset

    return get_visual_preset(
        args.preset,
        n_frames=getattr(args, "frames", None),
        n_views=getattr(args, "views", None),
        width=getattr(args, "size", None),
        height=getattr(args, "size", None),
        spp=getattr(args, "spp", None),
    )


def _generate_video(args) -> int:
    from liphys.render.video import generate_video, truth_path

    video = generate_video(
        args.data,
        args.out,
        _visual_preset(args),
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
    asked = _visual_preset(args).n_frames
    short = f" (all the scene has; the preset renders {asked})" if video.n_frames < asked else ""
    print(
        f"wrote {args.out}: {video.n_frames} frames{short} x {len(video.frames[0])} views "
        f"({n} images, {video.size[0]}x{video.size[1]}); true particles in "
        f"{truth_path(args.out)}"
    )
    return 0


def _train_renderer(args) -> int:
    from liphys.stages.renderer import make_renderer_config, train_renderer

    if args.resume is not None:
        metrics = train_renderer(args.resume, None, progress=not args.quiet)
        run = args.resume
    else:
        if not args.videos or args.out is None:
            raise ConfigError("give VIDEO... and --out RUN (or --resume RUN)")
        preset = _visual_preset(args)
        cfg = make_renderer_config(
            args.videos,
            preset,
            args.preset,
            particles=args.particles,
            iterations=args.iterations,
            frames=args.frame,
            holdout_views=args.holdout_views,
            lr=args.lr,
            seed=args.seed,
            device=args.device,
            init=args.init,
            query=args.query,
        )
        metrics = train_renderer(
            args.out,
            cfg,
            rays_per_batch=preset.rays_per_batch,
            checkpoint_every=preset.renderer_checkpoint_every,
            progress=not args.quiet,
        )
        run = args.out
    which = "held-out" if metrics["heldout"] else "training"
    start = f" (from {metrics['psnr_start']:.2f} dB)" if "psnr_start" in metrics else ""
    print(f"wrote {run}: PSNR {metrics['psnr']:.2f} dB{start} on {metrics['views']} {which} views")
    return 0


def _estimate_initial(args) -> int:
    from liphys.data.video import VideoFolder
    from liphys.render.video import truth_path
    from liphys.stages.initial_state import estimate_initial, write_estimate

    video = VideoFolder(args.video)
    out = args.out or _initial_out(args.video)
    est = estimate_initial(
        video,
        _visual_preset(args),
        frame=args.frame,
        sampling=args.sampling,
        seed=args.seed,
        progress=not args.quiet,
    )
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


def _learn_particles(args) -> int:
    from liphys.stages.learn import learn_particles

    for flag, value in (("--renderer", args.renderer), ("--container", args.container),
                        ("--initial", args.initial), ("--reuse", args.reuse),
                        ("--stop-after", args.stop_after)):  # fmt: skip
        if value is not None:
            raise ConfigError(
                f"{flag} is for learning from a video; {args.video} is a particle file, whose "
                "first frame, container and walls are its own"
            )
    fluid = learn_particles(
        args.video,
        args.simulator,
        args.out,
        scene=args.scene_name,
        preset=args.preset,
        frames=args.frames,
        gradients=args.gradients,
        seed=args.seed,
        progress=not args.quiet,
        method=args.method,
    )
    if args.method == "sysid":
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
    if args.renderer is None:
        raise ConfigError("learning from a video needs --renderer (a renderer run folder)")
    if args.scene_name is not None:
        raise ConfigError("--scene-name picks a scene of a particle file; a video has one")
    fluid = learn(
        args.video,
        args.simulator,
        args.renderer,
        args.out,
        preset=args.preset,
        container=args.container,
        frames=args.frames,
        gradients=args.gradients,
        recompute=args.recompute,
        seed=args.seed,
        progress=not args.quiet,
        method=args.method,
        reuse=args.reuse,
        initial=args.initial,
        stop_after=args.stop_after,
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
        c = fluid["stage_c"]
        what = f"photometric {c['photometric_before']:.5f} -> {c['photometric_after']:.5f}"
    elif args.method == "ours":
        b, c = fluid["stage_b"], fluid["stage_c"]
        what = (
            f"Stage B photometric {b['photometric_before']:.5f} -> "
            f"{b['photometric_after']:.5f}, Stage C photometric {c['photometric_before']:.5f}"
            f" -> {c['photometric_after']:.5f}, KL {c['kl_before']:.4f} -> {c['kl_after']:.4f}"
        )
    else:
        m = fluid[args.method]
        what = f"photometric {m['photometric_before']:.5f} -> {m['photometric_after']:.5f}"
        if "properties" in fluid:
            p = fluid["properties"]
            what += f"; fitted viscosity {p['viscosity']:.4f}, density {p['density']:.0f}"
    print(
        f"wrote {args.out}: {fluid['n_particles']} particles; {what}; simulate it with "
        f"liphys simulate {args.out} --body bunny --out OUT.h5"
    )
    return 0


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

        preset = _visual_preset(args)
        generate_video(out, args.video, preset, split="rollout", workers=args.workers,
                       seed=args.seed, progress=not args.quiet)  # fmt: skip
        print(f"wrote {args.video}: the simulation rendered by the ground-truth renderer")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="liphys", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    gen = sub.add_parser(
        "generate", help="ground truth: SPlisHSPlasH datasets and Mitsuba multi-view videos"
    )
    gsub = gen.add_subparsers(dest="what", required=True)
    gp = gsub.add_parser("particles", help="the particle dataset (train and test splits)")
    _add_common(gp)
    gp.add_argument("--train", type=int, default=None, help="override the number of train scenes")
    gp.add_argument("--test", type=int, default=None, help="override the number of test scenes")
    gp.add_argument(
        "--viscosity",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=None,
        help="viscosity sampling range (default 0.01 0.4)",
    )
    gp.add_argument(
        "--density",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=None,
        help="density sampling range, kg/m^3 (default 500 2000)",
    )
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
    ge = gsub.add_parser("eval-sets", help="the evaluation sets of Appendix C.3 and Section 5.3")
    _add_common(ge)
    ge.add_argument(
        "--per-set", type=int, default=None, help="override sequences per property set (paper: 50)"
    )
    ge.add_argument("--no-two-fluids", action="store_true", help="skip the two-fluid sets")
    ge.add_argument("--report", action="store_true", help="also run the sensitivity report")
    ge.set_defaults(func=_generate)
    gr = gsub.add_parser(
        "response",
        help="the response set: starts simulated at six viscosities and once from a start "
        "moved by 0.5 mm (evaluate response reads it)",
    )
    _add_common(gr)
    gr.add_argument(
        "--starts", type=int, default=12, help="starts, each run at every viscosity (default 12)"
    )
    gr.set_defaults(func=_generate)
    gs = gsub.add_parser("sensitivity", help="how much each hidden property moves trajectories")
    _add_common(gs)
    gs.set_defaults(func=_sensitivity)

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

    tr = sub.add_parser("train", help="train a model (Stage A simulator, PhysNeRF renderer)")
    tsub = tr.add_subparsers(dest="what", required=True)
    ts = tsub.add_parser("simulator", help="Stage A on a particle dataset; resumable")
    ts.add_argument("--data", type=Path, default=None, help="particle dataset folder (train.h5)")
    ts.add_argument("--out", type=Path, default=None, help="new run folder")
    ts.add_argument("--resume", type=Path, default=None, help="go on with this run folder")
    ts.add_argument(
        "--model",
        default="probabilistic",
        help="probabilistic | global_latent | cconv | sysid (default probabilistic)",
    )
    ts.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    ts.add_argument("--iterations", type=int, default=None, help="override the iterations")
    ts.add_argument("--batch-size", type=int, default=None, help="override windows per batch")
    ts.add_argument("--lr", type=float, default=None, help="override the learning rate")
    ts.add_argument("--beta", type=float, default=None, help="KL weight (default 0.1, Eq. 2)")
    ts.add_argument(
        "--window",
        type=int,
        nargs=2,
        default=None,
        metavar=("GIVEN", "PREDICTED"),
        help="frames given and predicted per window (default: the preset's; the paper: 2 2)",
    )
    ts.add_argument(
        "--kl-floor",
        type=float,
        default=None,
        help="free bits: KL (nats per particle and step) not pushed below this (default 0)",
    )
    ts.add_argument(
        "--init",
        default=None,
        help="warm start: dlf (published CConv) | a Sys-ID model (e.g. small-sysid; its "
        "viscosity and density inputs become latent dimensions 0 and 1) | a trained model of "
        "the same kind, copied whole to fine-tune it (e.g. small-cconv for --model cconv) | "
        "none (default: preset)",
    )
    ts.add_argument(
        "--noise", type=float, default=None, help="std of input position noise, m (preset)"
    )
    ts.add_argument(
        "--rotate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="random rotation of windows about the vertical (default: preset)",
    )
    ts.add_argument(
        "--position-grad",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="gradients through the geometry of predicted positions (default: preset)",
    )
    ts.add_argument(
        "--transition",
        choices=("cconv", "sph_viscosity"),
        default=None,
        help="cconv (the paper's: gravity, then the network) or sph_viscosity (--model sysid: "
        "SPlisHSPlasH's Standard viscosity with each particle's nu, implicit, before the "
        "network) (default: preset)",
    )
    ts.add_argument(
        "--conserve-momentum",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="remove the linear and angular momentum change of fluid bodies that no wall "
        "reaches from the network's correction (default: preset, off)",
    )
    ts.add_argument(
        "--integrator",
        choices=("dlf", "ballistic"),
        default=None,
        help="the step before the network's correction: dlf (DeepLagrangianFluids'; a free "
        "body falls half of g dt^2 a step short) or ballistic (exact in free fall; velocity "
        "(p_t - p_t-1)/dt + g dt/2 everywhere) (default: preset)",
    )
    ts.add_argument(
        "--velocity-input",
        choices=("absolute", "relative"),
        default=None,
        help="what the network reads of the velocities: absolute (DeepLagrangianFluids') or "
        "relative (to its neighbourhood's mean, plus that mean where walls are near, so a "
        "flying body is corrected alike at any speed) (default: preset)",
    )
    ts.add_argument(
        "--latent-std",
        type=float,
        default=None,
        help="initial std of the prior's and posterior's latents, their means starting at "
        "zero (default: the heads' own initialisation, std about 0.69)",
    )
    ts.add_argument(
        "--burn-in",
        type=int,
        default=None,
        metavar="B",
        help="the first B given frames of a window are read by the latent chains without "
        "gradient or KL (a longer history for B forward passes; default 0)",
    )
    ts.add_argument(
        "--max-start",
        type=int,
        default=None,
        metavar="F",
        help="training windows start before frame F (default: anywhere)",
    )
    ts.add_argument(
        "--latent-lr",
        type=float,
        default=None,
        help="Adam's rate for the encoder, prior and posterior, on the same schedule "
        "(default: --lr for every weight)",
    )
    ts.add_argument(
        "--freeze-transition",
        type=int,
        default=None,
        metavar="N",
        help="keep the transition's weights fixed for the first N iterations (default 0)",
    )
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    ts.add_argument("--quiet", action="store_true", help="no progress bar")
    ts.set_defaults(func=_train)

    trr = tsub.add_parser(
        "renderer", help="PhysNeRF on videos with known particles (pretrain or --init fine-tune)"
    )
    trr.add_argument("videos", type=Path, nargs="*", help="video folders")
    trr.add_argument("--out", type=Path, default=None, help="new run folder")
    trr.add_argument("--resume", type=Path, default=None, help="go on with this run folder")
    trr.add_argument(
        "--particles",
        type=Path,
        action="append",
        default=None,
        help="particle file per video (default: the true particles beside each video)",
    )
    trr.add_argument(
        "--frame", type=int, action="append", default=None, help="frame to use (repeatable)"
    )
    trr.add_argument(
        "--holdout-views", type=int, default=0, help="last views of each frame kept for PSNR"
    )
    trr.add_argument("--init", type=Path, default=None, help="start from this renderer run")
    trr.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    trr.add_argument("--iterations", type=int, default=None)
    trr.add_argument("--lr", type=float, default=None)
    trr.add_argument("--seed", type=int, default=0)
    trr.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    trr.add_argument("--query", default="fused", help="ball query: fused (default) | plain")
    trr.add_argument("--quiet", action="store_true")
    trr.set_defaults(func=_train_renderer)

    es = sub.add_parser(
        "estimate-initial", help="the first frame's particles from a video's images"
    )
    es.add_argument("video", type=Path, help="video folder")
    es.add_argument("--out", type=Path, default=None, help="output folder (default VIDEO.initial)")
    es.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    es.add_argument("--frame", type=int, default=0)
    es.add_argument(
        "--sampling", default="random", help="random (default, the paper's) | relaxed | lattice"
    )
    es.add_argument(
        "--truth", type=Path, default=None, help="true particles to compare with (reporting only)"
    )
    es.add_argument("--seed", type=int, default=0)
    es.add_argument("--quiet", action="store_true")
    es.set_defaults(func=_estimate_initial)

    ev = sub.add_parser("evaluate", help="evaluate trained models (Table 2, renderer PSNR)")
    esub = ev.add_subparsers(dest="what", required=True)
    ep = esub.add_parser("particles", help="particle-space errors on the held-out test scenes")
    ep.add_argument("runs", type=Path, nargs="*", help="run folders of liphys train simulator")
    ep.add_argument("--data", type=Path, default=None, help="dataset (default: the first run's)")
    ep.add_argument("--out", type=Path, required=True, help="folder for the table and rollouts")
    ep.add_argument("--preset", default=None, help="evaluation sizes (default: the run's)")
    ep.add_argument("--scenes", type=int, default=None, help="override test scenes evaluated")
    ep.add_argument("--samples", type=int, default=None, help="override latent samples")
    ep.add_argument("--steps", type=int, default=None, help="override predicted frames (190)")
    ep.add_argument("--rollouts", type=int, default=2, help="scenes whose rollouts are saved")
    ep.add_argument(
        "--no-constant-velocity", action="store_true", help="leave out the no-learning baseline"
    )
    ep.add_argument(
        "--latent-means",
        action="store_true",
        help="also run latent models on their latent means (no sampling)",
    )
    ep.add_argument(
        "--clamped",
        action="store_true",
        help="also rows whose rollouts are pushed back into the container (a diagnostic)",
    )
    ep.add_argument("--device", default="cpu")
    ep.add_argument(
        "--workers",
        type=int,
        default=1,
        help="scenes evaluated in parallel, one process and thread each (CPU; same numbers)",
    )
    ep.add_argument("--quiet", action="store_true")
    ep.set_defaults(func=_evaluate)
    eq = esub.add_parser("probe", help="linear probe of viscosity from a latent model's latents")
    eq.add_argument("run", type=Path, help="run folder, checkpoint or shipped model name")
    eq.add_argument("--data", type=Path, default=None, help="dataset (default: the run's)")
    eq.add_argument("--train-scenes", type=int, default=200, help="scenes the probe is fit on")
    eq.add_argument("--test-scenes", type=int, default=None, help="test scenes (default all)")
    eq.add_argument("--frames", type=int, default=50, help="frames the posterior reads")
    eq.add_argument(
        "--chain",
        choices=("posterior", "prior"),
        default="posterior",
        help="whose latent means are probed (default: the posterior's, as in training)",
    )
    eq.add_argument("--out", type=Path, default=None, help="write the result as JSON")
    eq.add_argument(
        "--untrained",
        action="store_true",
        help="control: probe the same architecture with fresh weights (seeded by --seed)",
    )
    eq.add_argument(
        "--controls",
        type=int,
        default=0,
        metavar="N",
        help="also probe N untrained copies of the architecture (seeds from --seed): random "
        "features of the flow already reveal some viscosity, so compare against these",
    )
    eq.add_argument(
        "--fluid", type=Path, action="append", default=None,
        help="also read the viscosity of a learned fluid (liphys learn folder; repeatable)",
    )  # fmt: skip
    eq.add_argument("--seed", type=int, default=0)
    eq.add_argument("--quiet", action="store_true")
    eq.set_defaults(func=_probe)

    eR = esub.add_parser(
        "response",
        help="one-to-one error beside what viscosity does, and the response to viscosity, on "
        "a response set (liphys generate response)",
    )
    eR.add_argument("models", nargs="+", help="run folders, checkpoints or shipped names")
    eR.add_argument("--data", type=Path, required=True, help="liphys generate response folder")
    eR.add_argument("--out", type=Path, default=None, help="folder for response.json/.md/.png")
    eR.add_argument("--given", type=int, default=2, help="given frames of a rollout (default 2)")
    eR.add_argument(
        "--no-identify",
        action="store_true",
        help="skip fitting a Sys-ID model's viscosity to each scene's perfect particles",
    )
    eR.add_argument(
        "--identify-by",
        action="append",
        choices=("particles", "silhouette"),
        default=None,
        help="what identification fits: the one-to-one particle error (default) or "
        "Gaussian-splat silhouettes of the true particles, perfect masks from 5 cameras "
        "(repeatable)",
    )
    eR.add_argument(
        "--identify-starts",
        type=int,
        default=None,
        help="identify on the first N starts only (default: all)",
    )
    eR.add_argument(
        "--learn",
        type=int,
        default=0,
        metavar="N",
        help="for each latent model: learn a fluid from the particles of each of the first N "
        "starts at every viscosity (liphys learn PARTICLES, kept under OUT/learned), read "
        "the viscosity from its latents and transfer it to the next start (default 0: none)",
    )
    eR.add_argument(
        "--learn-frames",
        type=int,
        default=25,
        help="frames a learned fluid observes (default 25)",
    )
    eR.add_argument(
        "--preset",
        default="small",
        help="the learn preset of --learn: tiny | small | paper (default small)",
    )
    eR.add_argument("--device", default="cpu")
    eR.add_argument("--quiet", action="store_true")
    eR.set_defaults(func=_evaluate_response)
    et = esub.add_parser(
        "transfer",
        help="Tables 3 and 4: learned fluids on novel geometries, boundaries and the future",
    )
    et.add_argument(
        "--fluid", action="append", required=True, metavar="PROPS=FLUID",
        help="a learned fluid and the property set of its video, e.g. rho1000_nu0.08=FLUID "
        "(repeat for each set)",
    )  # fmt: skip
    et.add_argument("--eval", type=Path, required=True, help="liphys generate eval-sets folder")
    et.add_argument(
        "--baseline", action="append", default=None,
        help="a baseline run or shipped name (repeatable; default small-cconv)",
    )  # fmt: skip
    et.add_argument(
        "--also", action="append", default=None, metavar="LABEL:PROPS=FLUID",
        help="a row that differs by property set, e.g. 'Sys-ID:rho1000_nu0.08=FLUID' "
        "(repeat for each set)",
    )  # fmt: skip
    et.add_argument("--samples", type=int, default=10, help="samples of latent models")
    et.add_argument("--scenes", type=int, default=None, help="scenes per set (default all)")
    et.add_argument(
        "--future-given",
        type=int,
        default=None,
        help="Table 4: true frames given before the rollout (default: five sixths of the "
        "cuboid scene's frames, the paper's 50 of 60)",
    )
    et.add_argument("--no-unadapted", action="store_true", help="skip the unadapted Stage A row")
    et.add_argument("--workers", type=int, default=1)
    et.add_argument("--out", type=Path, required=True)
    et.add_argument("--quiet", action="store_true")
    et.set_defaults(func=_evaluate_transfer)

    ew = esub.add_parser(
        "sweep", help="which viscosity of a Sys-ID model best explains a learned fluid's video"
    )
    ew.add_argument("fluid", type=Path, help="a liphys learn folder (its first frame, renderer)")
    ew.add_argument("--simulator", default="small-sysid", help="Sys-ID model (default small-sysid)")
    ew.add_argument(
        "--viscosity", type=float, nargs="+",
        default=[0.02, 0.04, 0.065, 0.08, 0.12, 0.2, 0.3],
    )  # fmt: skip
    ew.add_argument("--density", type=float, default=1000.0)
    ew.add_argument("--rays", type=int, default=2048, help="fixed rays per frame")
    ew.add_argument("--out", type=Path, default=None, help="write the curve as JSON")
    ew.add_argument("--quiet", action="store_true")
    ew.set_defaults(func=_sweep)

    er = esub.add_parser("renderer", help="PSNR of a renderer on a video, from given particles")
    er.add_argument("run", type=Path, help="renderer run folder (or checkpoint)")
    er.add_argument("--video", type=Path, required=True)
    er.add_argument("--particles", type=Path, required=True, help="particle file")
    er.add_argument("--frame", type=int, default=0)
    er.add_argument("--view", type=int, action="append", default=None, help="view (repeatable)")
    er.add_argument("--device", default="cpu")
    er.set_defaults(func=_evaluate_renderer)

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

    pl = sub.add_parser("plot", help="training curves of run folders (log.csv)")
    pl.add_argument("runs", type=Path, nargs="+")
    pl.add_argument("--out", type=Path, required=True, help="output .png")
    pl.add_argument("--smooth", type=int, default=50, help="running-mean window (default 50)")
    pl.set_defaults(func=_plot)

    cc = sub.add_parser(
        "convert-checkpoint",
        help="rewrite a checkpoint of an older liphys as plain data the safe loader reads",
    )
    cc.add_argument("checkpoint", type=Path)
    cc.add_argument("--out", type=Path, required=True, help="the converted file (new)")
    cc.add_argument(
        "--trust",
        action="store_true",
        help="the file is from a source you trust (converting unpickles it unsafely)",
    )
    cc.set_defaults(func=_convert_checkpoint)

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
        "--simulator", required=True, help="probabilistic Stage A model: run, checkpoint or name"
    )
    le.add_argument(
        "--renderer", default=None, help="pretrained renderer run folder (needed for a video)"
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
    le.add_argument(
        "--gradients", choices=("full", "detached"), default=None,
        help="Stage B: through the whole rollout (default) or one step (Algorithm 1)",
    )  # fmt: skip
    le.add_argument(
        "--recompute", action=argparse.BooleanOptionalAction, default=None,
        help="Stage B: recompute each step in the backward pass (less memory)",
    )  # fmt: skip
    le.add_argument(
        "--method", choices=("ours", "no_stage_b", "neurofluid", "sysid"), default="ours",
        help="ours (Stages B and C, default); no_stage_b (Stage C on the photometric error "
        "alone); baselines: neurofluid (fine-tune all of the transition), sysid (fit a "
        "Sys-ID model's viscosity and density)",
    )  # fmt: skip
    le.add_argument(
        "--initial", type=Path, default=None,
        help="a particle file whose first frame replaces the estimate (Ours†: the truth)",
    )  # fmt: skip
    le.add_argument(
        "--reuse", type=Path, default=None,
        help="take the first frame and warmed-up renderer of this fluid folder (same video)",
    )  # fmt: skip
    le.add_argument(
        "--stop-after", choices=("initial", "renderer"), default=None,
        help="end after the first frame or the renderer warm-up (to --reuse them elsewhere)",
    )  # fmt: skip
    le.add_argument("--seed", type=int, default=0)
    le.add_argument("--quiet", action="store_true")
    le.set_defaults(func=_learn)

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

    mo = sub.add_parser("models", help="the shipped pretrained simulators, usable by name")
    mo.add_argument(
        "--markdown",
        action="store_true",
        help="their figures as one Markdown table (the one docs/RESULTS.md opens with)",
    )
    mo.set_defaults(func=_models)

    inf = sub.add_parser("info", help="summarise a dataset folder or split file")
    inf.add_argument("path", type=Path)
    inf.set_defaults(func=_info)

    de = sub.add_parser(
        "demo",
        help="the whole method on one fluid: a Cuboid video, learn, simulate a Bunny in the "
        "pillar box, compare with CConv and the truth (about 10 minutes)",
    )
    de.add_argument("--out", type=Path, default=Path("runs/demo"))
    de.add_argument("--preset", default="demo", help="demo (default) | tiny | small")
    de.add_argument(
        "--simulator",
        default=None,
        help="the probabilistic simulator learned into (default: small-probabilistic; at "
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
        help="the renderer fine-tuned on the video's first frame (default: small-renderer; "
        "at --preset tiny one trained on the way)",
    )
    de.add_argument("--seed", type=int, default=0)
    de.add_argument("--workers", type=int, default=2)
    de.add_argument("--cache", type=Path, default=None)
    de.add_argument("--quiet", action="store_true")
    de.set_defaults(func=_demo)
    return ap


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM ends a run as Ctrl-C does: workers killed, resumable


def _initial_out(video) -> Path:
    """``estimate-initial``'s default output folder: ``VIDEO.initial`` beside the video."""
    return Path(video).with_name(Path(video).name + ".initial")


def _output_folder(args) -> Path | None:
    """The folder a long command writes, which it holds a lock on while it runs."""
    if args.cmd == "generate" and args.what in ("particles", "eval-sets", "video", "response"):
        return args.out
    if args.cmd == "train":  # a --resume folder that does not exist is not created
        if args.resume is not None:
            return args.resume if Path(args.resume).is_dir() else None
        return args.out
    if args.cmd == "estimate-initial":
        return args.out or _initial_out(args.video)
    if args.cmd == "evaluate" and args.what in ("particles", "transfer"):
        return args.out
    if args.cmd == "evaluate" and args.what == "response":
        return args.out
    if args.cmd in ("demo", "learn"):
        return args.out
    return None


_WRITE_ERRNOS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is used up",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EFBIG: "the file is larger than this system allows",
}


def _run(args) -> int:
    import os

    folder = _output_folder(args)
    if folder is None or int(os.environ.get("RANK", "0")) != 0:  # torchrun: rank 0 holds it
        return args.func(args)
    from liphys.procs import FolderLock

    with FolderLock(folder):
        return args.func(args)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, LiphysWarning):
        print(f"liphys: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    with warnings.catch_warnings():
        warnings.simplefilter("always", LiphysWarning)
        warnings.showwarning = _show_warning
        return _main(args)


def _main(args) -> int:
    try:
        return _run(args)
    except LiphysError as e:
        print(f"liphys: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of the output went away (liphys info | head)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        where = f" ({e.filename})" if e.filename else ""
        print(
            f"liphys: error: could not write{where}: {_WRITE_ERRNOS[e.errno]} ({e.strerror}). "
            "Files finished before are kept, and a half-written one never replaces them; "
            "free space or fix the folder's permissions, then run the same command again",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("liphys: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
