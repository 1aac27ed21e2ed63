"""``liphys demo`` (``make demo``): the whole method on one fluid, at a size for a laptop.

1. Ground truth with SPlisHSPlasH: a Cuboid of a fluid with hidden properties falling
   in the default box (the observed scene), and a Bunny of the same fluid dropped into
   the pillar box (a geometry and a boundary the method never sees).
2. A multi-view video of the Cuboid (Mitsuba).
3. ``learn``: the first frame from the images, Stage B (from the latent search) and
   Stage C through the shipped probabilistic simulator, by ``learn``'s default losses
   (the silhouettes and each frame's visual hull; no renderer).
4. ``simulate``: the learned fluid from the Bunny's true first frame, and the shipped
   CConv (no video, no latent) from the same frame.
5. ``demo.gif`` (truth, ours, CConv side by side) and the d̄ of each against the truth.

Every step is resumable; the same command again reuses what is done.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from liphys.data.files import write_json_atomic

PROPERTIES = (1000.0, 0.08)
"""(density kg/m^3, viscosity) of the hidden fluid: the paper's second property set."""


def demo_specs(preset, seed: int) -> dict:
    """The observed Cuboid and the novel Bunny-in-the-pillar-box scenes."""
    from liphys.generate.recipes import eval_set_specs
    from liphys.scenes.scene import SceneSpec
    from liphys.transfer import _placed_body

    density, viscosity = PROPERTIES
    tag = f"rho{density:g}_nu{viscosity:g}"
    cuboid = eval_set_specs(preset, seed, two_fluids=False)[f"cuboid_{tag}"]
    bunny = _placed_body("bunny", "pillar", preset.particle_radius, seed, None, PROPERTIES)
    novel = SceneSpec(
        name="novel_0000",
        container="pillar",
        particle_radius=preset.particle_radius,
        bodies=[bunny],
        n_frames=preset.eval_frames,
        fps=preset.fps,
        seed=seed,
        tags={"split": "novel", "density": density, "viscosity": viscosity, "body": "bunny"},
    )
    return {"observed": cuboid, "novel": [novel]}


SHIPPED = {"simulator": "small-probabilistic-log", "baseline": "small-cconv",
           "renderer": "small-renderer"}  # fmt: skip
"""The models the demo uses at the ``demo`` and ``small`` presets (particle radius 0.05 m):
a probabilistic simulator whose latents read a viscosity, so that the learned fluid's
reading is printed beside the hidden truth. The renderer only for a photometric loss."""


LATENT_STRUCTURE = {"integrator": "ballistic", "transition": "sph_viscosity",
                    "conserve_momentum": True, "velocity_input": "relative"}  # fmt: skip
"""The tiny demo simulator's structure: the exact free-fall step, SPlisHSPlasH's viscosity
term driven by latent dimension 0 (so the learned fluid's latents read a viscosity),
momentum kept, relative velocities (the shipped models' recipe, docs/RESULTS.md)."""


def tiny_models(out: Path, seed: int, workers: int, cache, progress: bool) -> dict[str, Path]:
    """Models for the ``tiny`` preset's particle radius (0.08 m), which no shipped model
    has: a tiny particle dataset, a probabilistic simulator and a CConv trained on it,
    and a renderer trained on a video of one of its training scenes (seconds each at
    the tiny sizes; resumable like every step)."""
    from liphys.generate import generate, particle_dataset_specs
    from liphys.presets import get_preset, get_visual_preset
    from liphys.render.video import generate_video
    from liphys.stages import make_config, start_or_resume
    from liphys.stages.renderer import make_renderer_config, train_renderer

    out = Path(out)
    gp = get_preset("tiny")
    data = out / "particles"
    generate(data, "particles", "tiny", gp, particle_dataset_specs(gp, seed), seed,
             workers=workers, cache_dir=cache, progress=progress)  # fmt: skip
    models = {}
    # The simulator has issue 24's structure (its latent reads a viscosity), in a folder
    # of its own so that a demo folder from before it resumes rather than refusing it.
    for key, kind, folder, structure in (
        ("simulator", "probabilistic", "probabilistic_visc", LATENT_STRUCTURE),
        ("baseline", "cconv", "cconv", {}),
    ):
        models[key] = out / folder
        cfg = make_config(data, kind, "tiny", seed=seed, **structure)
        start_or_resume(models[key], cfg, progress)
    vp = get_visual_preset("tiny")
    video = out / "train_video"
    if not (video / "transforms.json").is_file():
        generate_video(data, video, vp, split="train", workers=workers, seed=seed,
                       progress=progress)  # fmt: skip
    models["renderer"] = out / "renderer"
    cfg = make_renderer_config([video], vp, "tiny", seed=seed, device="cpu")
    train_renderer(models["renderer"], cfg, vp.rays_per_batch, vp.renderer_checkpoint_every,
                   progress)  # fmt: skip
    return models


def run_demo(
    out,
    preset: str = "demo",
    simulator: str | None = None,
    baseline: str | None = None,
    renderer: str | None = None,
    seed: int = 0,
    workers: int = 2,
    cache=None,
    progress: bool = True,
    loss: str | None = None,
) -> dict:
    """Run (or resume) the demo into ``out``; returns the figures it prints. Models left
    out are the shipped ones (``SHIPPED``), or at the ``tiny`` preset ones trained on
    the way (``tiny_models``). ``loss``: ``learn``'s observation losses (None: its
    default, which needs no renderer). Where the simulator's latents read a viscosity,
    Stage B starts from the latent search (``--b-latent-search``)."""
    from liphys.eval.identify import fitted_viscosity
    from liphys.eval.metrics import mean_nearest_distance
    from liphys.generate import generate
    from liphys.presets import get_preset, get_visual_preset
    from liphys.render.video import generate_video
    from liphys.stages import load_simulator
    from liphys.stages.configs import parse_loss
    from liphys.stages.learn import learn, learn_preset
    from liphys.transfer import simulate
    from liphys.viz import load_scenes, side_by_side_animation

    out = Path(out)
    gen_preset = get_preset("small" if preset == "demo" else preset)
    given = {"simulator": simulator, "baseline": baseline, "renderer": renderer}
    if preset == "tiny" and None in given.values():
        trained = tiny_models(out / "models", seed, workers, cache, progress)
        given = {k: v if v is not None else trained[k] for k, v in given.items()}
    simulator, baseline, renderer = (
        given[k] if given[k] is not None else SHIPPED[k]
        for k in ("simulator", "baseline", "renderer")
    )
    truth = out / "truth"
    summary = generate(
        truth, "demo", preset, gen_preset, demo_specs(gen_preset, seed), seed,
        workers=workers, cache_dir=cache, progress=progress,
    )  # fmt: skip
    if progress:
        print(summary.table())
    video = out / "cuboid_video"
    if not (video / "transforms.json").is_file():
        generate_video(truth / "observed.h5", video, get_visual_preset(preset), split="observed",
                       workers=workers, seed=seed, progress=progress)  # fmt: skip
    fluid = out / "fluid"
    photometric = "photometric" in parse_loss(loss or learn_preset(preset).stage_b.loss)
    reads = getattr(load_simulator(simulator)[0], "reads_viscosity", False)
    info = learn(video, simulator, renderer if photometric else None, fluid, preset=preset,
                 seed=seed, progress=progress, loss=loss,
                 stage_b={"latent_search": True} if reads else None)  # fmt: skip
    loss_name = next(k[: -len("_before")] for k in info["stage_b"] if k.endswith("_before"))
    novel = truth / "novel.h5"
    sims = {}
    for name, model in (("ours", fluid), ("cconv", baseline)):
        path = out / f"novel_{name}.h5"
        simulate(model, path, scene=novel, frames=gen_preset.eval_frames, seed=seed,
                 progress=progress)  # fmt: skip
        sims[name] = load_scenes(path, limit=1)[0]
    (true,) = load_scenes(novel, limit=1)
    dbar = {
        k: 1000 * float(mean_nearest_distance(_t(r.positions[1:]), _t(true.positions[1:])))
        for k, r in sims.items()
    }
    gif = side_by_side_animation(
        [(true, "DFSPH truth"), (sims["ours"], "ours (learned from the video)"),
         (sims["cconv"], "CConv (no video)")],
        out / "demo.gif",
    )  # fmt: skip
    result = {
        "hidden_properties": {"density": PROPERTIES[0], "viscosity": PROPERTIES[1]},
        # None where the simulator's latents do not read a viscosity (an older transition)
        "viscosity_read": fitted_viscosity(fluid),
        "observed_frames": info["observed_frames"],
        "particles_estimated": info["n_particles"],
        "loss": loss_name,
        "stage_b": {k: info["stage_b"][f"{loss_name}_{k}"] for k in ("before", "after")},
        "stage_c": {k: info["stage_c"][k] for k in ("kl_before", "kl_after")},
        "novel_scene": "Bunny in the pillar box",
        "dbar_mm": dbar,
        "gif": str(gif),
    }
    write_json_atomic(out / "demo.json", result)
    return result


def _t(a: np.ndarray):
    import torch

    return torch.from_numpy(np.asarray(a, np.float32))


def _reading(result: dict) -> str:
    truth = result["hidden_properties"]["viscosity"]
    nu = result.get("viscosity_read")
    if nu is None:
        return (f"the simulator's latents do not read a viscosity (hidden truth {truth:g}); "
                "a model trained with --transition sph_viscosity reads one")  # fmt: skip
    return f"viscosity read from the learned latents {nu:.3g}, the hidden truth {truth:g}"


def summary_lines(result: dict) -> list[str]:
    d = result["dbar_mm"]
    b, c = result["stage_b"], result["stage_c"]
    return [
        f"learned from {result['particles_estimated']} estimated particles, video frames "
        f"{result['observed_frames'][0]}..{result['observed_frames'][1]}: Stage B "
        f"{result['loss']} {b['before']:.5f} -> {b['after']:.5f}, Stage C KL "
        f"{c['kl_before']:.3f} -> {c['kl_after']:.3f}",
        f"{result['novel_scene']}, d-bar against the DFSPH truth: ours {d['ours']:.1f} mm, "
        f"CConv {d['cconv']:.1f} mm ({d['ours'] / d['cconv']:.2f}x)",
        _reading(result),
        f"wrote {result['gif']} (truth | ours | CConv) and demo.json",
        json.dumps(result["hidden_properties"]),
    ]
