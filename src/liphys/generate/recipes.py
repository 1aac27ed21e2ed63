"""Scene recipes: the paper's particle dataset and evaluation sets as ``SceneSpec`` lists.

Each scene draws from its own generator seeded by (seed, split, index), so scene i is
the same whatever the number of scenes, and the same seed gives the same scenes.
"""

from __future__ import annotations

import zlib

import numpy as np

from liphys.errors import ConfigError
from liphys.presets import GeneratePreset
from liphys.scenes import RandomBlob, make_body, random_rotation, yaw_rotation
from liphys.scenes.bodies import SuperEllipsoid
from liphys.scenes.scene import BodyPlacement, SceneSpec, place_bodies

# Appendix C.3: the three hidden property sets, as (density kg/m^3, viscosity).
EVAL_PROPERTY_SETS = ((2000.0, 0.065), (1000.0, 0.08), (500.0, 0.2))
# Section 5.3: two fluids in one container, the denser and the more viscous.
TWO_FLUID_PROPERTIES = ((2000.0, 0.065), (500.0, 0.2))
# Random training bodies: volume log-uniform in this range before scaling (m^3); at
# r = 0.025 and scale U(0.8, 1.2) it spans about the paper's 273 to 19,682 particles.
TRAIN_VOLUME = (0.06, 1.4)


def _rng(seed: int, split: str, i: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(split.encode()), i])


def _horizontal_velocity(rng) -> list[float]:
    return [float(rng.uniform(-2, 2)), 0.0, float(rng.uniform(-2, 2))]


def _try_place(rng, container, radius, draw, modes, attempts=50, max_bottom=1.5):
    """Draw bodies with ``draw(rng)`` and place them; redraw when they do not fit."""
    last = None
    for _ in range(attempts):
        bodies = draw(rng)
        try:
            place_bodies(rng, container, bodies, radius, modes, max_bottom=max_bottom, tries=40)
            return bodies
        except ConfigError as e:
            last = e
    raise ConfigError(f"no placement found after {attempts} draws: {last}")


def _random_body(rng, preset: GeneratePreset, volume: tuple[float, float]) -> BodyPlacement:
    vol = float(np.exp(rng.uniform(*np.log(volume))))
    body = RandomBlob.random(rng, vol) if rng.random() < 0.5 else SuperEllipsoid.random(rng, vol)
    return BodyPlacement(
        body.name,
        body.params(),
        viscosity=float(rng.uniform(*preset.viscosity_range)),
        density=float(rng.uniform(*preset.density_range)),
        rotation=random_rotation(rng).tolist(),
        scale=float(rng.uniform(0.8, 1.2)),
        velocity=_horizontal_velocity(rng),
    )


def _train_body(rng, preset: GeneratePreset) -> list[BodyPlacement]:
    return [_random_body(rng, preset, TRAIN_VOLUME)]


def _train_two_bodies(rng, preset: GeneratePreset) -> list[BodyPlacement]:
    """Two random bodies of half the single body's volume range, each with its own
    viscosity and density drawn from the preset's ranges: density acts between them
    (Section 5.3's two fluids, with random properties instead of two fixed sets)."""
    half = (TRAIN_VOLUME[0] / 2, TRAIN_VOLUME[1] / 2)
    return [_random_body(rng, preset, half), _random_body(rng, preset, half)]


def particle_dataset_specs(
    preset: GeneratePreset, seed: int, two_fluids: float = 0.0
) -> dict[str, list[SceneSpec]]:
    """Appendix C.1: random bodies falling in the default box, nu ~ U(0.01, 0.4),
    rho ~ U(500, 2000) (the preset's ranges), random rotation, scale U(0.8, 1.2),
    horizontal velocity U(-2, 2).

    ``two_fluids``: the fraction of scenes (in each split) that hold two bodies of
    different fluids instead of one. Which scenes is drawn from a stream of its own, so
    the one-fluid scenes are the same as at 0 (the paper's dataset)."""
    if not (isinstance(two_fluids, (int, float)) and 0.0 <= two_fluids <= 1.0):
        raise ConfigError(
            f"the two-fluid fraction must be between 0 and 1 (a share of the scenes), "
            f"got {two_fluids!r}"
        )
    out = {}
    for split, n in (("train", preset.n_train), ("test", preset.n_test)):
        if n == 0:
            continue  # no empty split files
        specs = []
        for i in range(n):
            rng = _rng(seed, split, i)
            two = two_fluids > 0 and _rng(seed, f"{split}/two_fluids", i).random() < two_fluids
            if two:
                draw, modes = (lambda g: _train_two_bodies(g, preset)), ["air", "air"]
            else:
                draw, modes = (lambda g: _train_body(g, preset)), ["air"]
            bodies = _try_place(rng, "box", preset.particle_radius, draw, modes)
            specs.append(
                SceneSpec(
                    name=f"{split}_{i:04d}",
                    container="box",
                    particle_radius=preset.particle_radius,
                    bodies=bodies,
                    n_frames=preset.n_frames,
                    fps=preset.fps,
                    seed=seed,
                    tags={"split": split, "index": i, **({"two_fluids": True} if two else {})},
                )
            )
        out[split] = specs
    return out


def _eval_body(rng, name: str, density: float, viscosity: float, scale=(0.8, 1.2)):
    b = make_body(name)
    if name == "dambreak":
        rot = yaw_rotation(float(rng.uniform(0, 2 * np.pi)))  # a dam stands upright
    else:
        rot = random_rotation(rng)
    return BodyPlacement(
        name,
        b.params(),
        viscosity=viscosity,
        density=density,
        rotation=rot.tolist(),
        scale=float(rng.uniform(*scale)),
        velocity=_horizontal_velocity(rng),
    )


def _prop_tag(density: float, viscosity: float) -> str:
    return f"rho{density:g}_nu{viscosity:g}"


def _spec_maker(preset: GeneratePreset, seed: int, frames: int):
    """``spec(split, i, container, bodies, tags)`` of an evaluation scene."""

    def spec(split, i, container, bodies, tags):
        return SceneSpec(
            name=f"{split}_{i:04d}",
            container=container,
            particle_radius=preset.particle_radius,
            bodies=bodies,
            n_frames=frames,
            fps=preset.fps,
            seed=seed,
            tags={"split": split, "index": i, **tags},
        )

    return spec


def _cuboid_split(spec, seed, split, r, density, viscosity, key=None):
    """The observed scene: the Cuboid dropped from the centre of the box. ``key``: the
    name its generator is seeded by (default ``split``; one key, one start)."""
    cub = BodyPlacement("cuboid", make_body("cuboid").params(), viscosity, density)
    place_bodies(_rng(seed, key or split, 0), "box", [cub], r, ["centre"], max_bottom=0.5)
    return [spec(split, 0, "box", [cub], {"density": density, "viscosity": viscosity})]


def _geometry_split(spec, seed, split, r, n, density, viscosity, key=None):
    """Bunny, Sphere or Dam Break in the default box, ``n`` scenes (``key``: as
    ``_cuboid_split``'s)."""
    specs = []
    for i in range(n):
        rng = _rng(seed, key or split, i)
        name = ("bunny", "sphere", "dambreak")[int(rng.integers(3))]
        mode = "wall" if name == "dambreak" else "air"

        def draw(g, nm=name, d=density, v=viscosity):
            return [_eval_body(g, nm, d, v)]

        bodies = _try_place(rng, "box", r, draw, [mode], max_bottom=1.0)
        tags = {"density": density, "viscosity": viscosity, "body": name}
        specs.append(spec(split, i, "box", bodies, tags))
    return specs


def _boundary_split(spec, seed, split, r, n, density, viscosity, key=None):
    """Dam Break in the pillar box, collapsing towards the pillar, ``n`` scenes (``key``:
    as ``_cuboid_split``'s)."""
    specs = []
    for i in range(n):
        rng = _rng(seed, key or split, i)
        bodies = _try_place(
            rng, "pillar", r,
            lambda g, d=density, v=viscosity: [_eval_body(g, "dambreak", d, v)],
            ["wall"],
        )  # fmt: skip
        tags = {"density": density, "viscosity": viscosity, "body": "dambreak"}
        specs.append(spec(split, i, "pillar", bodies, tags))
    return specs


def eval_set_specs(
    preset: GeneratePreset, seed: int, two_fluids: bool = True
) -> dict[str, list[SceneSpec]]:
    """Appendix C.3 (and Section 5.3 with ``two_fluids``), one split per set and property
    set: ``cuboid_<props>`` (the observed scene, no randomisation), ``geometry_<props>``
    (Bunny, Sphere, Dam Break in the default box), ``boundary_<props>`` (Dam Break in
    the pillar box), and ``twofluid_observed`` / ``twofluid_geometry``."""
    r, n, frames = preset.particle_radius, preset.eval_per_set, preset.eval_frames
    out: dict[str, list[SceneSpec]] = {}
    spec = _spec_maker(preset, seed, frames)
    for density, viscosity in EVAL_PROPERTY_SETS:
        tag = _prop_tag(density, viscosity)
        out[f"cuboid_{tag}"] = _cuboid_split(spec, seed, f"cuboid_{tag}", r, density, viscosity)
        split = f"geometry_{tag}"
        out[split] = _geometry_split(spec, seed, split, r, n, density, viscosity)
        split = f"boundary_{tag}"
        out[split] = _boundary_split(spec, seed, split, r, n, density, viscosity)

    if two_fluids:
        (rho_a, nu_a), (rho_b, nu_b) = TWO_FLUID_PROPERTIES
        # Observed: the lighter fluid below, the denser dropped onto it, so it sinks through.
        size = [0.8, 0.6, 0.8]
        light = BodyPlacement("cuboid", {"size": size}, nu_b, rho_b)
        dense = BodyPlacement("cuboid", {"size": size}, nu_a, rho_a)
        rng = _rng(seed, "twofluid_observed", 0)
        place_bodies(rng, "box", [light], r, ["centre"], max_bottom=0.0)
        place_bodies(rng, "box", [dense], r, ["centre"], max_bottom=0.6 + 0.4 + 4 * r)
        out["twofluid_observed"] = [
            spec(
                "twofluid_observed",
                0,
                "box",
                [dense, light],
                {"bodies": "dense cuboid above light cuboid"},
            )
        ]
        split = "twofluid_geometry"
        specs = []
        for i in range(n):
            rng = _rng(seed, split, i)

            def draw(g):
                names = [("bunny", "sphere")[int(g.integers(2))] for _ in range(2)]
                return [
                    _eval_body(g, names[0], rho_a, nu_a, scale=(0.5, 0.65)),
                    _eval_body(g, names[1], rho_b, nu_b, scale=(0.5, 0.65)),
                ]

            bodies = _try_place(rng, "box", r, draw, ["air", "air"], max_bottom=1.2)
            specs.append(spec(split, i, "box", bodies, {"bodies": "dense + light"}))
        out[split] = specs
    return out


# Issue 24's yardstick: one start at several viscosities, and once moved a little.
RESPONSE_VISCOSITIES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.4)
RESPONSE_SHIFT = 5e-4
"""m: how far the shifted start is moved (in a random direction), for the floor."""
RESPONSE_DENSITY = 1000.0


def response_split(viscosity: float) -> str:
    """The split of the response set that holds every start at ``viscosity``."""
    return f"nu{viscosity:g}"


def shifted_split(viscosity: float) -> str:
    """The split that holds every start at ``viscosity`` run from its moved start."""
    return f"shifted_nu{viscosity:g}"


def response_specs(
    preset: GeneratePreset, seed: int, starts: int = 12, frames: int | None = None
) -> dict[str, list[SceneSpec]]:
    """The response set: ``starts`` starts, each simulated at every viscosity of
    ``RESPONSE_VISCOSITIES`` (split ``nu<ν>``, scene ``start_<i>``, the same particles
    in the same places in every split) and once more at each viscosity from the start
    moved by ``RESPONSE_SHIFT`` (split ``shifted_nu<ν>``): the predictability floor, which
    depends on the viscosity (a thin fluid splashes, and splashes amplify a small
    change). Two thirds of the starts are the test recipe's (a random body, rotation,
    scale and horizontal velocity, placed in the air); the rest are thrown bodies
    (Sphere, Bunny or a random body, thrown upwards at 1-3 m/s from low in the box),
    which fly free for longer. ``frames``: frames per scene (default: the preset's
    evaluation frames plus one, 61 at ``small``)."""
    if starts < 1:
        raise ConfigError(f"the response set needs at least one start, got {starts}")
    r = preset.particle_radius
    frames = preset.eval_frames + 1 if frames is None else int(frames)
    if frames < 4:
        raise ConfigError(f"a response scene needs at least 4 frames, got {frames}")
    n_recipe = max(1, (2 * starts + 2) // 3)
    placements: list[tuple[BodyPlacement, dict]] = []
    for i in range(starts):
        rng = _rng(seed, "response", i)
        if i < n_recipe:
            (body,) = _try_place(rng, "box", r, lambda g: _train_body(g, preset), ["air"])
            tags = {"start": "test recipe"}
        else:
            name = ("sphere", "bunny", "random")[(i - n_recipe) % 3]

            def draw(g, nm=name):
                if nm == "random":
                    b = _random_body(g, preset, TRAIN_VOLUME)
                else:
                    b = _eval_body(g, nm, RESPONSE_DENSITY, 0.1, scale=(0.5, 0.7))
                b.velocity = [float(g.uniform(-1.5, 1.5)), float(g.uniform(1, 3)), 0.0]
                b.velocity[2] = float(g.uniform(-1.5, 1.5))
                return [b]

            (body,) = _try_place(rng, "box", r, draw, ["air"], max_bottom=0.6)
            tags = {"start": f"thrown {name}"}
        direction = rng.normal(size=3)
        shift = (RESPONSE_SHIFT * direction / np.linalg.norm(direction)).tolist()
        placements.append((body, {**tags, "shift": shift}))

    def spec(split, i, body, viscosity, tags):
        return SceneSpec(
            name=f"start_{i:02d}",
            container="box",
            particle_radius=r,
            bodies=[
                BodyPlacement(
                    body.body,
                    body.params,
                    viscosity,
                    RESPONSE_DENSITY,
                    body.rotation,
                    body.scale,
                    list(body.translation),
                    list(body.velocity),
                )
            ],
            n_frames=frames,
            fps=preset.fps,
            seed=seed,
            tags={"split": split, "index": i, "viscosity": viscosity, **tags},
        )

    out: dict[str, list[SceneSpec]] = {}
    for nu in RESPONSE_VISCOSITIES:
        split = response_split(nu)
        out[split] = [spec(split, i, b, nu, t) for i, (b, t) in enumerate(placements)]
    for nu in RESPONSE_VISCOSITIES:
        split = shifted_split(nu)
        out[split] = []
        for i, (b, t) in enumerate(placements):
            s = spec(split, i, b, nu, t)
            s.bodies[0].translation = [
                a + d for a, d in zip(b.translation, t["shift"], strict=True)
            ]
            out[split].append(s)
    return out


# Issue 25's identification benchmark from video.
IDENTIFY_VISCOSITIES = (0.01, 0.03, 0.08, 0.2, 0.4)
IDENTIFY_THROWN_VELOCITY = (1.2, 2.0, -0.8)
"""m/s: the thrown Sphere's first velocity (a video that matches no training scene)."""


def identify_specs(
    preset: GeneratePreset, seed: int, per_set: int = 10, frames: int | None = None
) -> dict[str, list[SceneSpec]]:
    """The identification benchmark (``liphys generate identify``): at every viscosity of
    ``IDENTIFY_VISCOSITIES`` (density ``RESPONSE_DENSITY``, which alone does not change a
    fluid's motion) the observed scenes ``cuboid_nu<ν>`` (the Cuboid dropped from the
    centre) and ``thrown_nu<ν>`` (a Sphere thrown at ``IDENTIFY_THROWN_VELOCITY`` from low
    in the box: no training scene starts moving), and the scenes a learned fluid is then
    run in, ``geometry_nu<ν>`` and ``boundary_nu<ν>`` (``per_set`` each, as the paper's
    evaluation sets); and the Cuboid of each of the paper's three property sets,
    ``cuboid_<props>``. Every split at one ν holds the same starts as at any other."""
    if per_set < 1:
        raise ConfigError(f"--per-set must be at least 1, got {per_set}")
    r = preset.particle_radius
    frames = preset.eval_frames if frames is None else int(frames)
    if frames < 4:
        raise ConfigError(f"an identification scene needs at least 4 frames, got {frames}")
    spec = _spec_maker(preset, seed, frames)
    out: dict[str, list[SceneSpec]] = {}
    for nu in IDENTIFY_VISCOSITIES:
        d, tag = RESPONSE_DENSITY, f"nu{nu:g}"
        # one seed key for every ν: the same starts, only the fluid differs
        out[f"cuboid_{tag}"] = _cuboid_split(spec, seed, f"cuboid_{tag}", r, d, nu, "cuboid")
        rng = _rng(seed, "thrown", 0)
        ball = _eval_body(rng, "sphere", d, nu, scale=(0.6, 0.6))
        ball.velocity = list(IDENTIFY_THROWN_VELOCITY)
        place_bodies(rng, "box", [ball], r, ["air"], max_bottom=0.4)
        tags = {"density": d, "viscosity": nu, "velocity": list(ball.velocity)}
        out[f"thrown_{tag}"] = [spec(f"thrown_{tag}", 0, "box", [ball], tags)]
        for kind, make in (("geometry", _geometry_split), ("boundary", _boundary_split)):
            out[f"{kind}_{tag}"] = make(spec, seed, f"{kind}_{tag}", r, per_set, d, nu, kind)
    for density, viscosity in EVAL_PROPERTY_SETS:
        split = f"cuboid_{_prop_tag(density, viscosity)}"
        out[split] = _cuboid_split(spec, seed, split, r, density, viscosity)
    return out
