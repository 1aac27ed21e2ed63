"""Containers of the user's own: a closed OBJ mesh the fluid lives inside (issue 11)."""

import numpy as np
import pytest
import torch

from liphys.cli import main
from liphys.errors import ConfigError
from liphys.scenes import make_container
from liphys.scenes.containers import _box_mesh, _cylinder_mesh, write_obj
from liphys.scenes.mesh_container import distance_to_triangles, winding_number


@pytest.fixture
def meshes(tmp_path):
    write_obj(tmp_path / "box.obj", *_box_mesh((-1, 0, -1), (1, 4, 1)))
    v, f = _box_mesh((-1, 0, -1), (1, 4, 1))
    write_obj(tmp_path / "box_inwards.obj", v, f[:, ::-1])
    write_obj(tmp_path / "tank.obj", *_cylinder_mesh(np.zeros(2), 0.9, 0.0, 2.5, 32))
    write_obj(tmp_path / "open.obj", v, f[1:])
    return tmp_path


def test_a_box_mesh_is_the_built_in_box(meshes):
    box = make_container("box")
    rng = np.random.default_rng(0)
    p = rng.uniform([-1.2, -0.2, -1.2], [1.2, 4.2, 1.2], (4000, 3))
    for name in ("box.obj", "box_inwards.obj"):  # either winding: faces are turned out
        m = make_container(str(meshes / name))
        assert m.lo == box.lo and m.hi == box.hi
        for margin in (0.0, 0.1, 0.3):
            np.testing.assert_array_equal(m.inside(p, margin), box.inside(p, margin))


def test_a_drawing_shows_a_meshs_sharp_edges(meshes):
    box = make_container(str(meshes / "box.obj")).feature_edges()
    assert box.shape == (12, 2, 3)  # a box's 12 edges, not its face diagonals
    np.testing.assert_allclose(np.linalg.norm(box[:, 1] - box[:, 0], axis=1).sum(), 4 * (2 + 4 + 2))
    assert len(make_container(str(meshes / "tank.obj")).feature_edges()) == 2 * 32  # the rims


def test_mesh_walls_carry_particles_like_the_built_in_ones(meshes):
    from scipy.spatial import cKDTree

    tank = make_container(str(meshes / "tank.obj"))
    tri = tank.triangles
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    for r in (0.05, 0.08):
        bp, bn = tank.boundary_particles(r)
        assert len(bp) / (area.sum() / (2 * r) ** 2) == pytest.approx(1.0, abs=0.06)
        assert cKDTree(bp).query(bp, k=2)[0][:, 1].min() >= 1.5 * r * (1 - 1e-9)
        np.testing.assert_allclose(np.linalg.norm(bn, axis=1), 1.0, atol=1e-6)
        assert distance_to_triangles(bp, tri).max() < 1e-9  # on the walls
        assert tank.inside(bp + 0.5 * r * bn).all()  # normals into the fluid
        assert not tank.inside(bp - 0.5 * r * bn).any()
        again = tank.boundary_particles(r)
        np.testing.assert_array_equal(again[0], bp)  # the same every time


def test_winding_number_and_distance_against_brute_force():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(5, 3, 3))
    q = rng.normal(size=(300, 3)) * 2
    # Dense barycentric samples of each triangle, edges and corners included.
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    dense = (tri[:, None, 0] + u[:, None] * (tri[:, None, 1] - tri[:, None, 0])
             + v[:, None] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)  # fmt: skip
    from scipy.spatial import cKDTree

    brute = cKDTree(dense).query(q)[0]
    d = distance_to_triangles(q, tri)
    assert np.all(d <= brute + 1e-9) and np.all(brute - d < 0.02)
    v, f = _cylinder_mesh(np.zeros(2), 1.0, 0.0, 1.0, 24)
    w = winding_number(np.array([[0, 0.5, 0], [0.5, 0.2, 0.1], [2, 0.5, 0], [0, 1.5, 0]]), v[f])
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-9)


def test_bad_meshes_are_refused_with_the_reason(meshes):
    with pytest.raises(ConfigError, match="closed"):
        make_container(str(meshes / "open.obj"))
    with pytest.raises(ConfigError, match="no such mesh"):
        make_container(str(meshes / "missing.obj"))
    (meshes / "bad.obj").write_text("v 0 0 0\nf 1 2 x\n")
    with pytest.raises(ConfigError, match="bad.obj:2"):
        make_container(str(meshes / "bad.obj"))
    with pytest.raises(ConfigError, match="MESH.obj"):
        make_container("bucket")


def test_a_body_is_placed_and_simulated_in_a_mesh_container(meshes, tmp_path):
    from liphys.data import ParticleFile
    from liphys.stages.learn import write_adapted
    from liphys.transfer import body_record
    from test_learn import _sim

    tank = str(meshes / "tank.obj")
    rec = body_record("sphere", tank, 0.08, 50.0, scale=0.5)
    assert make_container(tank).inside(rec.positions[0], margin=0.08).all()
    assert rec.name.startswith("sphere_tank-") and rec.attrs["container"] == tank
    torch.manual_seed(0)
    write_adapted(tmp_path / "sim.pt", _sim("cconv"), "untrained", {})
    out = tmp_path / "s.h5"
    argv = ["simulate", str(tmp_path / "sim.pt"), "--body", "sphere", "--container", tank]
    assert main([*argv, "--scale", "0.5", "--frames", "5", "--out", str(out), "--quiet"]) == 0
    with ParticleFile(out) as pf:
        got = pf.read(pf.scenes[0])
    np.testing.assert_allclose(
        got.boundary_positions, make_container(tank).boundary_particles(0.08)[0], atol=1e-6
    )
    assert main(["show", str(out), "--out", str(tmp_path / "s.png")]) == 0
    bad = [*argv[:-2], "--container", str(meshes / "open.obj"), "--frames", "5"]
    assert main([*bad, "--out", str(tmp_path / "t.h5"), "--quiet"]) == 2
    assert not (tmp_path / "t.h5").exists()
