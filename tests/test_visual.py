"""The visual side: cameras, video folders, ground-truth renders, PhysNeRF, initial state."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch

from liphys.cameras import (
    Intrinsics,
    camera_rays,
    check_rigid,
    hemisphere_rig,
    look_at,
    project,
    ray_box,
)
from liphys.data.h5 import SceneRecord, write_scene_file
from liphys.data.video import VideoFolder
from liphys.errors import ConfigError, DatasetError
from liphys.models.physnerf import (
    PhysNeRF,
    PhysNeRFConfig,
    ball_query,
    particle_encoding,
    positional_encoding,
)
from liphys.presets import get_visual_preset
from liphys.render.video import generate_video, truth_path
from liphys.scenes import make_container
from liphys.scenes.bodies import Cuboid

R = 0.08  # the tiny preset's particle radius


def _cuboid_file(path, n_frames=3, radius=R):
    """A tiny Cuboid falling straight down (positions as the solver would sample them)."""
    x0 = Cuboid().sample(radius) + np.array([0.0, 1.0, 0.0])
    return _falling_file(path, [(x0, 0.08, 1000.0)], n_frames, radius)


def _falling_file(path, bodies, n_frames=3, radius=R, name="cuboid", split="test"):
    """A scene file of ``bodies`` (``(positions, viscosity, density)`` each, body 0 first)
    falling straight down together, 4 cm a frame."""
    x0 = np.concatenate([b[0] for b in bodies])
    pos = np.stack([x0 - [0.0, 0.04 * t, 0.0] for t in range(n_frames)]).astype(np.float32)
    sizes = [len(b[0]) for b in bodies]
    per = lambda j: np.repeat([b[j] for b in bodies], sizes).astype(np.float32)  # noqa: E731
    bp, bn = make_container("box").boundary_particles(radius)
    rec = SceneRecord(
        name=name,
        positions=pos,
        velocities=np.zeros_like(pos),
        frame_times=np.arange(n_frames) * 0.02,
        body_index=np.repeat(np.arange(len(bodies)), sizes).astype(np.int16),
        viscosity=per(1),
        density=per(2),
        boundary_positions=bp,
        boundary_normals=bn,
        attrs={"particle_radius": radius, "container": "box", "fps": 50.0, "dt": 0.02},
    )
    write_scene_file(path, split, rec)
    return path


@pytest.fixture(scope="module")
def cuboid_video(tmp_path_factory):
    """A Cuboid rendered from 6 views of 32 x 32 pixels, 3 frames."""
    d = tmp_path_factory.mktemp("video")
    data = _cuboid_file(d / "cuboid.h5")
    preset = get_visual_preset("tiny", width=32, height=32, n_views=6, spp=8)
    return generate_video(data, d / "cuboid", preset, workers=1, progress=False)


def _copy(video: VideoFolder, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(video.path, dst)
    return dst


# -- cameras ----------------------------------------------------------------------------
def test_hemisphere_rig_looks_at_target_from_above():
    target = np.array([0.2, 1.0, -0.1])
    intr = Intrinsics.from_fov(40, 64, 48)
    rig = hemisphere_rig(20, target, 3.0, seed=3)
    eyes = np.array([m[:3, 3] for m in rig])
    assert np.all(eyes[:, 1] > target[1])  # upper hemisphere
    np.testing.assert_allclose(np.linalg.norm(eyes - target, axis=1), 3.0, rtol=1e-9)
    for m in rig:
        assert check_rigid(m) is None
        uv, front = project(target[None], m, intr)
        assert front[0]
        np.testing.assert_allclose(uv[0], [32, 24], atol=1e-6)  # the image centre
    # Spread: no two cameras closer than a fifth of the mean spacing on the sphere.
    dirs = (eyes - target) / 3.0
    cos = dirs @ dirs.T - 2 * np.eye(20)
    assert cos.max() < math.cos(0.2 * math.sqrt(2 * math.pi / 20))
    assert not np.allclose(hemisphere_rig(20, target, 3.0, seed=4)[0], rig[0])


def test_rays_pass_through_the_pixels_they_project_to():
    m = look_at([1.0, 2.0, 3.0], [0.0, 0.5, 0.0])
    intr = Intrinsics(30.0, 28.0, 9.5, 7.0, 20, 16)
    o, d = camera_rays(torch.from_numpy(m), intr)
    assert o.shape == (320, 3)
    np.testing.assert_allclose(d.norm(dim=1).numpy(), 1.0, atol=1e-6)
    pts = (o + 2.5 * d).numpy()
    uv, front = project(pts, m, intr)
    assert front.all()
    v, u = np.meshgrid(np.arange(16), np.arange(20), indexing="ij")
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1) + 0.5, atol=1e-4)


def test_ray_box_entry_and_exit():
    o = torch.tensor([[0.0, 0.5, -3.0], [5.0, 5.0, 5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    near, far, hit = ray_box(o, d, [-1, 0, -1], [1, 1, 1])
    assert hit.tolist() == [True, False]
    assert near[0].item() == pytest.approx(2.0) and far[0].item() == pytest.approx(4.0)


def test_check_rigid_names_what_is_wrong():
    m = look_at([1, 1, 1], [0, 0, 0])
    assert check_rigid(m) is None
    assert "orthonormal" in check_rigid(np.diag([2.0, 1, 1, 1]))
    assert "reflection" in check_rigid(np.diag([-1.0, 1, 1, 1]))
    assert "last row" in check_rigid(np.vstack([m[:3], [0, 0, 1, 1]]))
    assert "shape" in check_rigid(np.eye(3))


# -- ground-truth video -----------------------------------------------------------------
def test_video_folder_layout_and_metadata(cuboid_video):
    v = cuboid_video
    assert v.n_frames == 3 and all(len(f) == 6 for f in v.frames)
    assert v.size == (32, 32)
    assert v.radius == pytest.approx(R)
    tf = json.loads((v.path / "transforms.json").read_text())
    assert {"camera_angle_x", "fl_x", "fl_y", "cx", "cy", "w", "h", "frames"} <= set(tf)
    assert sorted({f["time"] for f in tf["frames"]}) == [0.0, 0.5, 1.0]  # D-NeRF time
    assert truth_path(v.path).is_file()
    assert not any(p.suffix == ".h5" for p in v.path.rglob("*"))  # truth stays outside
    im = v.images(0)
    assert im.shape == (6, 32, 32, 4) and im.dtype == np.float32
    assert 0 < (im[..., 3] > 0.5).mean() < 0.6  # fluid and plain background both seen


def test_cameras_project_the_fluid_where_it_was_drawn(cuboid_video):
    """The known 3D particles, projected with transforms.json's cameras, land on pixels
    the renderer drew as fluid, and rays through the pixels drawn as background pass far
    from every particle."""
    v = cuboid_video
    from liphys.stages.renderer import read_particles

    x = read_particles(truth_path(v.path))[0]
    im = v.images(0)
    for k, view in enumerate(v.frames[0]):
        uv, front = project(x, view.c2w, view.intr)
        assert front.all()
        px = np.floor(uv).astype(int)
        alpha = im[k, px[:, 1], px[:, 0], 3]
        assert (alpha > 0.5).mean() > 0.97, k
        # ...and the fluid's pixels are where the particles project (silhouette boxes).
        ys, xs = np.nonzero(im[k, ..., 3] > 0.5)
        assert abs(xs.min() - px[:, 0].min()) <= 2 and abs(xs.max() - px[:, 0].max()) <= 2
        assert abs(ys.min() - px[:, 1].min()) <= 2 and abs(ys.max() - px[:, 1].max()) <= 2
        o, d = camera_rays(torch.from_numpy(view.c2w), view.intr)
        rel = x[None] - o.numpy()[:, None]
        along = (rel * d.numpy()[:, None]).sum(-1, keepdims=True)
        miss = np.linalg.norm(rel - along * d.numpy()[:, None], axis=-1).min(1)  # [pixels]
        a = im[k, ..., 3].reshape(-1)
        assert (a[miss > 3 * R] < 0.5).all() and (miss > 3 * R).sum() > 100
        assert (a[miss < 0.5 * R] > 0.5).mean() > 0.95


def test_generate_video_resumes_and_frames_differ(cuboid_video, tmp_path):
    dst = _copy(cuboid_video, tmp_path)
    (dst / "images" / "f001_v02.png").unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (dst / "images").iterdir()}
    preset = get_visual_preset("tiny", width=32, height=32, n_views=6, spp=8)
    src = truth_path(cuboid_video.path)
    shutil.copy(src, tmp_path / "cuboid.h5")
    generate_video(tmp_path / "cuboid.h5", dst, preset, workers=1, progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in (dst / "images").iterdir()}
    assert "f001_v02.png" in after
    assert after["f000_v00.png"] == before["f000_v00.png"]  # frame 0 was not re-rendered
    a, b = VideoFolder(dst).images(0), VideoFolder(dst).images(2)
    assert np.abs(a[..., 3] - b[..., 3]).sum() > 1.0  # the cuboid fell between frames


def test_dielectric_material_renders(tmp_path):
    from liphys.render.pbr import reconstruct_surface, render_views

    x = Cuboid((0.4, 0.4, 0.4)).sample(0.05) + [0.0, 1.0, 0.0]
    v, f, n = reconstruct_surface(x, 0.05)
    assert len(f) > 100 and np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    cam = look_at([0.0, 2.0, 2.5], [0.0, 1.0, 0.0])
    intr = Intrinsics.from_fov(40, 24, 24)
    (im,) = render_views(v, f, n, [cam], intr, 8, material="dielectric")
    assert im.shape == (24, 24, 4) and (im[..., 3] > 0.5).any() and (im[..., 3] < 0.5).any()
    with pytest.raises(ConfigError, match="material"):
        render_views(v, f, n, [cam], intr, 4, material="chrome")
    with pytest.raises(ConfigError, match="variant"):
        render_views(v, f, n, [cam], intr, 4, variant="cuda_ad_rgb")
    with pytest.raises(ConfigError, match="principal point"):
        render_views(v, f, n, [cam], Intrinsics(20.0, 20.0, 10.0, 12.0, 24, 24), 4)


def test_video_images_dataset_and_info(cuboid_video, capsys):
    from liphys.cli import main
    from liphys.data import VideoImages

    ds = VideoImages(cuboid_video.path)
    assert len(ds) == 18
    item = ds[7]
    assert (item["frame"], item["view"], item["time"]) == (1, 1, 0.5)
    assert item["rgba"].shape == (32, 32, 4)
    np.testing.assert_array_equal(item["rgba"].numpy(), cuboid_video.images(1)[1])
    np.testing.assert_allclose(item["c2w"].numpy(), cuboid_video.frames[1][1].c2w, atol=1e-6)
    loader = torch.utils.data.DataLoader(ds, batch_size=6)
    assert next(iter(loader))["rgba"].shape == (6, 32, 32, 4)
    assert main(["info", str(cuboid_video.path)]) == 0
    assert "3 frames x 6 views of 32x32" in capsys.readouterr().out


def test_reads_a_nerf_synthetic_style_folder(cuboid_video, tmp_path):
    """Blender-style: file_path without .png, camera_angle_x only, 3x4 matrices."""
    dst = _copy(cuboid_video, tmp_path)
    tf = json.loads((dst / "transforms.json").read_text())
    tf = {"camera_angle_x": tf["camera_angle_x"], "frames": tf["frames"]}
    for fr in tf["frames"]:
        fr["file_path"] = "./" + fr["file_path"][: -len(".png")]
        fr["transform_matrix"] = fr["transform_matrix"][:3]
    (dst / "transforms.json").write_text(json.dumps(tf))
    v = VideoFolder(dst)
    assert v.n_frames == 3 and len(v.frames[1]) == 6
    ref = cuboid_video.frames[1][3]
    np.testing.assert_allclose(v.frames[1][3].c2w, ref.c2w)
    assert v.frames[1][3].intr.fl_x == pytest.approx(ref.intr.fl_x)


def _edit(dst, fn):
    tf = json.loads((dst / "transforms.json").read_text())
    fn(tf)
    (dst / "transforms.json").write_text(json.dumps(tf))


def test_bad_video_folders_name_the_file(cuboid_video, tmp_path):
    import imageio.v3 as iio

    dst = _copy(cuboid_video, tmp_path)
    (dst / "images" / "f002_v01.png").unlink()
    with pytest.raises(DatasetError, match="missing.*f002_v01.png"):
        VideoFolder(dst)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)
    iio.imwrite(dst / "images" / "f001_v04.png", np.zeros((20, 32, 4), np.uint8))
    with pytest.raises(DatasetError, match=r"f001_v04.png.*32x20"):
        VideoFolder(dst)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)

    def shear(tf):
        tf["frames"][7]["transform_matrix"][0][1] += 0.3

    _edit(dst, shear)
    with pytest.raises(DatasetError, match=r"frames\[7\] \(f001_v01.png\).*rigid"):
        VideoFolder(dst)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)
    _edit(dst, lambda tf: tf["frames"][4].pop("time"))
    with pytest.raises(DatasetError, match=r"frames\[4\] \(images/f000_v04.png\) has no 'time'"):
        VideoFolder(dst)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)

    def look_away(tf):
        for fr in tf["frames"]:
            if fr["time"] == 0.5:
                m = np.asarray(fr["transform_matrix"])
                m[:3, :3] = m[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turn round
                fr["transform_matrix"] = m.tolist()

    _edit(dst, look_away)
    with pytest.raises(DatasetError, match="no camera at time 0.5 looks at the scene"):
        VideoFolder(dst)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)
    for p in (dst / "images").glob("f002_*.png"):
        iio.imwrite(p, np.zeros((32, 32, 4), np.uint8))
    v = VideoFolder(dst)
    with pytest.raises(DatasetError, match="no view of frame 2 shows the fluid.*f002_v00.png"):
        v.images(2)
    shutil.rmtree(dst)

    dst = _copy(cuboid_video, tmp_path)
    (dst / "scene.json").unlink()
    with pytest.raises(DatasetError, match="scene.json: missing"):
        VideoFolder(dst)


# -- PhysNeRF ---------------------------------------------------------------------------
def _brute_ball(points, particles, radius, k):
    out = []
    for p in points:
        d = np.linalg.norm(particles - p, axis=1)
        idx = [i for i in np.argsort(d, kind="stable") if d[i] <= radius][:k]
        out.append(idx)
    return out


@pytest.mark.parametrize("backend", ["fused", "sort", "plain"])
def test_ball_query_matches_brute_force(backend):
    g = torch.Generator().manual_seed(0)
    particles = torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.5
    points = torch.rand(400, 3, generator=g, dtype=torch.float64) * 0.7 - 0.1
    index, mask = ball_query(points, particles, 0.08, 7, backend)
    ref = _brute_ball(points.numpy(), particles.numpy(), 0.08, 7)
    assert mask.sum().item() == sum(len(r) for r in ref) > 0
    for q, r in enumerate(ref):
        assert index[q][mask[q]].tolist() == r
    assert (mask.sum(1) == 7).any() and (mask.sum(1) == 0).any()
    e_i, e_m = ball_query(points[:0], particles, 0.08, 7, backend)
    assert e_i.shape == (0, 7) and not e_m.any()
    _, none = ball_query(points, particles[:0], 0.08, 7, backend)
    assert not none.any()


def test_particle_encoding_matches_the_formulas():
    g = torch.Generator().manual_seed(1)
    particles = torch.rand(40, 3, generator=g, dtype=torch.float64) * 0.3
    x = torch.tensor([[0.15, 0.15, 0.15], [2.0, 2.0, 2.0]], dtype=torch.float64)
    o = torch.zeros(2, 3, dtype=torch.float64) - 1.0
    rs = 0.12
    index, mask = ball_query(x, particles, rs, 20)
    pc, sp, vd, dc = particle_encoding(x, o, particles, index, mask, rs)
    nb = particles[index[0][mask[0]]].numpy()
    d = np.linalg.norm(nb - x[0].numpy(), axis=1)
    w = np.maximum(1 - (d / rs) ** 3, 0)
    assert sp[0].item() == pytest.approx(w.sum())
    np.testing.assert_allclose(pc[0].numpy(), (w[:, None] * nb).sum(0) / w.sum())
    assert vd[0].item() == pytest.approx(np.abs(d - d.mean()).mean())
    c = pc[0].numpy() + 1.0
    np.testing.assert_allclose(dc[0].numpy(), c / np.linalg.norm(c))
    assert sp[1].item() == 0.0  # nothing in reach


def test_positional_encoding_layout():
    x = torch.tensor([[0.25, -0.5]])
    e = positional_encoding(x, 3)
    assert e.shape == (1, 2 + 2 * 2 * 3)
    assert e[0, 2].item() == pytest.approx(math.sin(math.pi * 0.25))
    assert e[0, 2 + 6].item() == pytest.approx(math.cos(math.pi * 0.25))


def _tiny_scene(dtype=torch.float64, n_fine=0):
    torch.manual_seed(0)
    cfg = PhysNeRFConfig(0.05, width=16, depth=2, n_coarse=24, n_fine=n_fine, n_neighbours=8)
    model = PhysNeRF(cfg).to(dtype)
    grid = torch.stack(
        torch.meshgrid(*[torch.arange(4, dtype=dtype) * 0.1] * 3, indexing="ij"), -1
    ).reshape(-1, 3) + torch.tensor([-0.15, 0.85, -0.15], dtype=dtype)
    particles = grid + 0.01 * torch.randn(grid.shape, dtype=dtype)
    cam = look_at([0.3, 1.6, 1.2], [0.0, 1.0, 0.0])
    intr = Intrinsics.from_fov(30, 6, 6)
    o, d = camera_rays(torch.from_numpy(cam), intr)
    o, d = o.to(dtype), d.to(dtype)
    near, far, hit = ray_box(o, d, [-0.4, 0.6, -0.4], [0.4, 1.4, 0.4])
    return model, particles, o[hit], d[hit], near[hit], far[hit]


def test_image_gradient_reaches_particle_positions():
    """Autograd's gradient of a rendered image w.r.t. particle positions matches central
    finite differences (coarse pass: the fine pass's sample placement is not
    differentiated, by design)."""
    model, particles, o, d, near, far = _tiny_scene()
    bg = torch.ones(3, dtype=torch.float64)
    wts = torch.rand(len(o), 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def loss(p):
        return (model(o, d, near, far, p, bg)["rgb"] * wts).sum()

    p = particles.clone().requires_grad_(True)
    loss(p).backward()
    grad = p.grad
    assert grad.abs().sum() > 0
    moved = torch.argsort(grad.abs().sum(1), descending=True)[:6]
    eps = 1e-6
    for i in moved.tolist():
        for a in range(3):
            dp = torch.zeros_like(particles)
            dp[i, a] = eps
            with torch.no_grad():
                fd = (loss(particles + dp) - loss(particles - dp)) / (2 * eps)
            assert fd.item() == pytest.approx(grad[i, a].item(), rel=1e-4, abs=1e-7)


def test_fine_pass_and_plain_query_agree_with_fused():
    model, particles, o, d, near, far = _tiny_scene(torch.float32, n_fine=16)
    bg = torch.ones(3)
    p = particles.float().requires_grad_(True)
    out = model(o.float(), d.float(), near.float(), far.float(), p, bg)
    out["rgb"].sum().backward()
    assert p.grad.abs().sum() > 0 and out["acc"].shape == (len(o),)
    plain = model(o.float(), d.float(), near.float(), far.float(), p, bg, query="plain")
    torch.testing.assert_close(plain["rgb"], out["rgb"])
    # No particle anywhere: the background, fully transparent.
    empty = model(o.float(), d.float(), near.float(), far.float(), p[:0], bg)
    torch.testing.assert_close(empty["rgb"], bg.expand(len(o), 3))
    assert empty["acc"].abs().max() == 0


def _renderer_cfg(video, tmp_path, **kw):
    from liphys.stages.renderer import make_renderer_config

    preset = get_visual_preset("tiny")
    return make_renderer_config([video.path], preset, "tiny", device="cpu", **kw), preset


def test_pretraining_raises_heldout_psnr(cuboid_video, tmp_path):
    from liphys.stages.renderer import RendererTrainer, train_renderer

    cfg, preset = _renderer_cfg(cuboid_video, tmp_path, frames=[0], holdout_views=2)
    before = RendererTrainer(tmp_path / "x", cfg, preset.rays_per_batch).evaluate()
    after = train_renderer(tmp_path / "run", cfg, preset.rays_per_batch, 30, progress=False)
    assert after["heldout"] and after["views"] == 2
    assert after["psnr"] > before["psnr"] + 3.0, (before, after)
    assert after["psnr_start"] == pytest.approx(before["psnr"])
    assert (tmp_path / "run" / "metrics.json").is_file()
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert len(log) == 1 + cfg.iterations


def test_renderer_resume_is_bit_identical(cuboid_video, tmp_path):
    from liphys.stages.renderer import load_renderer, train_renderer

    cfg, preset = _renderer_cfg(cuboid_video, tmp_path, iterations=12)
    train_renderer(tmp_path / "a", cfg, 64, 6, progress=False)
    cfg_short, _ = _renderer_cfg(cuboid_video, tmp_path, iterations=12)
    # Stop the second run after 6 steps (as if interrupted), then resume it.
    from liphys.stages import renderer as rmod

    orig = rmod.RendererTrainer.train_step
    calls = {"n": 0}

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt
        return orig(self)

    rmod.RendererTrainer.train_step = flaky
    try:
        with pytest.raises(KeyboardInterrupt):
            train_renderer(tmp_path / "b", cfg_short, 64, 6, progress=False)
    finally:
        rmod.RendererTrainer.train_step = orig
    train_renderer(tmp_path / "b", None, progress=False)
    a, b = load_renderer(tmp_path / "a"), load_renderer(tmp_path / "b")
    for (ka, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka
    assert len((tmp_path / "b" / "log.csv").read_text().splitlines()) == 13
    # The same config again resumes the finished run (nothing to do); another is refused.
    before = sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir())
    train_renderer(tmp_path / "a", cfg, 64, 6, progress=False)
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir()) == before
    from dataclasses import replace

    with pytest.raises(ConfigError, match="holds another renderer run .*lr"):
        train_renderer(tmp_path / "a", replace(cfg, lr=cfg.lr * 2), 64, 6, progress=False)


def test_renderer_refuses_wrong_inputs(cuboid_video, tmp_path):
    from liphys.stages.renderer import make_renderer_config

    preset = get_visual_preset("tiny")
    with pytest.raises(DatasetError, match="pass --particles"):
        dst = _copy(cuboid_video, tmp_path)
        make_renderer_config([dst], preset, "tiny")
    with pytest.raises(ConfigError, match="2 particle files"):
        make_renderer_config(
            [cuboid_video.path], preset, "tiny", particles=[truth_path(cuboid_video.path)] * 2
        )


# -- initial state ----------------------------------------------------------------------
def test_initial_state_of_a_rendered_cuboid_overlaps_the_truth(cuboid_video, tmp_path):
    from liphys.stages.initial_state import compare_to_truth, estimate_initial, write_estimate
    from liphys.stages.renderer import read_particles

    preset = get_visual_preset("tiny")
    est = estimate_initial(cuboid_video, preset, sampling="random", progress=False)
    truth = read_particles(truth_path(cuboid_video.path))[0]
    c = compare_to_truth(est.positions, truth, R)
    print(f"cuboid initial state: {c}")
    assert c["iou"] > 0.6
    assert c["est_to_true_mm"] < 1000 * 1.5 * R and c["true_to_est_mm"] < 1000 * 1.5 * R
    # The dataset's particle density; at 24 voxels across, the tiny grid loses the edges.
    assert 0.6 < len(est.positions) / len(truth) < 1.4
    assert est.occupied.sum() <= est.hull.sum()
    # Occupancy is the fitted field's opacity over the preset's threshold, inside the
    # cache; a stricter threshold carves more (the 0.5 of earlier versions lost 13-29 %
    # of the volume on the small preset's videos).
    from scipy import ndimage

    fluid = (est.alpha > preset.grid_threshold) & est.hull
    np.testing.assert_array_equal(est.occupied, ndimage.binary_fill_holes(fluid))
    strict = estimate_initial(
        cuboid_video,
        dataclasses.replace(preset, grid_threshold=0.5),
        progress=False,
        sampling="random",
    )
    assert strict.occupied.sum() < est.occupied.sum()
    assert not (strict.occupied & ~est.occupied).any()
    lattice = estimate_initial(cuboid_video, preset, sampling="lattice", progress=False)
    spacing = np.diff(np.unique(lattice.positions[:, 0].round(5)))
    np.testing.assert_allclose(spacing, 2 * R, atol=1e-5)
    report = write_estimate(
        est, cuboid_video, tmp_path / "est", truth=truth_path(cuboid_video.path)
    )
    assert report["comparison"]["iou"] == pytest.approx(c["iou"])
    for name in ("initial.h5", "initial.png", "estimate.json", "occupancy.npz"):
        assert (tmp_path / "est" / name).is_file()
    back = read_particles(tmp_path / "est" / "initial.h5")
    np.testing.assert_array_equal(back[0], est.positions)


def test_relaxed_sampling_spreads_particles_inside_the_voxels():
    from scipy.spatial import cKDTree

    from liphys.stages.initial_state import _inside, sample_particles

    occupied = np.zeros((12, 12, 12), bool)
    occupied[2:10, 2:9, 3:10] = True
    lo, h, r = np.zeros(3), 0.05, 0.04
    rnd = sample_particles(occupied, lo, h, r, "random", 0)
    rel = sample_particles(occupied, lo, h, r, "relaxed", 0)
    assert len(rel) == len(rnd) == round(occupied.sum() * h**3 / (2 * r) ** 3)
    assert _inside(occupied, lo, h, rel).all()
    gap = [cKDTree(x).query(x, k=2)[0][:, 1] for x in (rnd, rel)]
    assert gap[0].min() < 0.5 * r and gap[1].min() > 0.6 * r  # no near-coincident pairs
    assert gap[1].mean() > 1.5 * gap[0].mean()


def test_compare_to_truth_is_one_for_the_same_set():
    x = Cuboid((0.4, 0.4, 0.4)).sample(0.05)
    c = __import__("liphys.stages.initial_state", fromlist=["x"]).compare_to_truth(x, x, 0.05)
    assert c["iou"] == 1.0 and c["est_to_true_mm"] == 0.0
    c2 = __import__("liphys.stages.initial_state", fromlist=["x"]).compare_to_truth(
        x + [0.3, 0, 0], x, 0.05
    )
    assert c2["iou"] < 0.5 and c2["est_to_true_mm"] > 50


def test_initial_state_needs_a_mask_from_alpha_or_a_plain_background(cuboid_video, tmp_path):
    import imageio.v3 as iio

    from liphys.stages.initial_state import estimate_initial

    dst = _copy(cuboid_video, tmp_path)
    for p in (dst / "images").glob("f000_*.png"):
        im = iio.imread(p)
        im[..., 3] = 255
        iio.imwrite(p, im)
    with pytest.raises(DatasetError, match="no alpha|show no background"):
        estimate_initial(dst, get_visual_preset("tiny"), progress=False)
    with pytest.raises(ConfigError, match="no frame 9"):
        estimate_initial(cuboid_video, get_visual_preset("tiny"), frame=9, progress=False)


# -- command line ------------------------------------------------------------------------
def test_cli_video_renderer_initial_state_and_pictures(tmp_path, capsys):
    from liphys.cli import main

    data = _cuboid_file(tmp_path / "cuboid.h5")
    video = tmp_path / "video"
    common = ["--preset", "tiny", "--quiet"]
    bad = ["generate", "video", "--data", str(data), "--out", str(tmp_path / "v5"), "--frames"]
    assert main([*bad, "5", *common]) == 2  # issue 28 (9): the scene has 3 frames
    assert "has 3 frames, fewer than --frames 5" in capsys.readouterr().err
    assert not (tmp_path / "v5" / "transforms.json").exists()
    assert main(["generate", "video", "--data", str(data), "--out", str(video), *common]) == 0
    assert VideoFolder(video).n_frames == 3
    run = tmp_path / "renderer"
    assert main(["train", "renderer", str(video), "--out", str(run), *common]) == 0
    assert main(["estimate-initial", str(video), *common]) == 0
    est = tmp_path / "video.initial"
    assert json.loads((est / "estimate.json").read_text())["comparison"]["iou"] > 0.3
    fine = tmp_path / "fine"
    argv = ["train", "renderer", str(video), "--out", str(fine), "--init", str(run)]
    argv += ["--particles", str(est / "initial.h5"), "--frame", "0", *common]
    assert main(argv) == 0
    tiny = get_visual_preset("tiny")
    assert tiny.finetune_iterations != tiny.renderer_iterations
    assert json.loads((fine / "config.json").read_text())["iterations"] == tiny.finetune_iterations
    grid = tmp_path / "grid.png"
    argv = ["show", str(video), "--renderer", str(fine), "--particles", str(est / "initial.h5")]
    assert main([*argv, "--out", str(grid)]) == 0
    assert grid.stat().st_size > 10_000
    gif = tmp_path / "video.gif"
    assert main(["show", str(video), "--out", str(gif)]) == 0
    import imageio.v3 as iio

    assert iio.imread(gif).shape[0] == 3  # one GIF frame per video frame
    assert main(["train", "renderer", "--resume", str(run), "--quiet"]) == 0  # already done
    argv = ["evaluate", "renderer", str(fine), "--video", str(video), "--view", "2"]
    assert main([*argv, "--particles", str(est / "initial.h5")]) == 0
    assert main([*argv, "--particles", str(est / "initial.h5"), "--view", "7"]) == 2
    assert "has 3 views, 0 to 2" in capsys.readouterr().err  # issue 28 (6)
    assert main(["estimate-initial", str(tmp_path / "nowhere")]) == 2


def test_reads_16_bit_and_grey_alpha_images_and_frame_intrinsics(cuboid_video, tmp_path):
    import imageio.v3 as iio

    dst = _copy(cuboid_video, tmp_path)
    ref = VideoFolder(dst).images(0)
    p16, pla = dst / "images" / "f000_v00.png", dst / "images" / "f000_v01.png"
    im16 = (ref[0, ..., 0] * 65535 / 3).round().astype(np.uint16)  # dim 16-bit grey
    iio.imwrite(p16, im16)
    la = np.stack(
        [(ref[1, ..., 0] * 255).astype(np.uint8), (ref[1, ..., 3] * 255).astype(np.uint8)], -1
    )
    iio.imwrite(pla, la)

    def own_fov(tf):
        tf["frames"][2]["camera_angle_x"] = 0.5

    _edit(dst, own_fov)
    v = VideoFolder(dst)
    im = v.images(0)
    np.testing.assert_allclose(im[0, ..., 1], im16 / 65535.0, atol=1e-6)
    assert (im[0, ..., 3] == 1).all()
    np.testing.assert_allclose(im[1, ..., 3], ref[1, ..., 3], atol=1 / 255)
    np.testing.assert_array_equal(im[1, ..., 0], im[1, ..., 2])
    assert v.frames[0][2].intr.fl_x == pytest.approx(16 / math.tan(0.25))
    assert v.frames[0][3].intr.fl_x == pytest.approx(cuboid_video.frames[0][3].intr.fl_x)


def test_ball_query_refuses_bad_input():
    p = torch.rand(10, 3)
    for backend in ("fused", "sort", "plain"):
        with pytest.raises(ConfigError):
            ball_query(p, p, 0.0, 4, backend)
        bad = p.clone()
        bad[3, 1] = float("nan")
        with pytest.raises(ConfigError):
            ball_query(p, bad, 0.1, 4, backend)
        with pytest.raises(ConfigError):
            ball_query(p[:, :2], p, 0.1, 4, backend)


def test_fine_tune_stopped_before_its_first_checkpoint_resumes_from_init(cuboid_video, tmp_path):
    from liphys.stages import renderer as rmod

    cfg, _ = _renderer_cfg(cuboid_video, tmp_path, iterations=4)
    rmod.train_renderer(tmp_path / "pre", cfg, 64, 4, progress=False)
    ft, _ = _renderer_cfg(cuboid_video, tmp_path, iterations=4, init=tmp_path / "pre", frames=[0])
    rmod.train_renderer(tmp_path / "ft_a", ft, 64, 4, progress=False)
    orig = rmod.RendererTrainer.train_step

    def stop(self):
        if self.step == 2:
            raise KeyboardInterrupt
        return orig(self)

    rmod.RendererTrainer.train_step = stop
    try:
        with pytest.raises(KeyboardInterrupt):
            rmod.train_renderer(tmp_path / "ft_b", ft, 64, 4, progress=False)
    finally:
        rmod.RendererTrainer.train_step = orig
    assert not list((tmp_path / "ft_b").glob("checkpoints/*.pt"))
    rmod.train_renderer(tmp_path / "ft_b", None, progress=False)
    a, b = rmod.load_renderer(tmp_path / "ft_a"), rmod.load_renderer(tmp_path / "ft_b")
    for va, vb in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb)


def test_held_out_views_are_never_sampled(cuboid_video):
    from liphys.stages.renderer import FrameRays

    fr = FrameRays(cuboid_video, 0, "cpu")
    flat = fr.sample(4000, torch.Generator().manual_seed(0), n_views=4)
    view = flat // (32 * 32)
    assert view.max() == 3 and len(torch.unique(view)) == 4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_physnerf_matches_cpu(cuboid_video, tmp_path):
    """On CUDA the ball query takes the grid search and a sort; images and particle
    gradients must match the CPU's fused path, and a renderer trains there."""
    from liphys.stages.renderer import train_renderer

    model, particles, o, d, near, far = _tiny_scene(torch.float32, n_fine=16)
    bg = torch.ones(3)
    outs = []
    for dev in ("cpu", "cuda"):
        m = model.to(dev)
        p = particles.float().to(dev).requires_grad_(True)
        rays = [t.float().to(dev) for t in (o, d, near, far)]
        out = m(*rays, p, bg.to(dev))
        out["rgb"].sum().backward()
        outs.append((out["rgb"].detach().cpu(), p.grad.cpu()))
    torch.testing.assert_close(outs[1][0], outs[0][0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(outs[1][1], outs[0][1], atol=1e-3, rtol=1e-3)
    cfg, _ = _renderer_cfg(cuboid_video, tmp_path, iterations=4)
    cfg.device = "cuda"
    metrics = train_renderer(tmp_path / "gpu", cfg, 64, 4, progress=False)
    assert math.isfinite(metrics["psnr"])


# -- Stage B ------------------------------------------------------------------------------
def test_stage_b_refuses_a_simulator_without_per_particle_latents(cuboid_video, tiny_particles):
    from liphys.models import build_simulator
    from liphys.stages import make_config
    from liphys.stages.stage_b import StageB, StageBConfig

    sim = build_simulator(make_config(tiny_particles, "cconv", "tiny").model)
    with pytest.raises(ConfigError, match="probabilistic simulator"):
        StageB(sim, None, cuboid_video, np.zeros((4, 3)), StageBConfig())
