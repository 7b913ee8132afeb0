"""Meshing and normals: plane and cylinder, robust local normal, mesh PLY."""

import numpy as np
import pytest

from peghole_cli.dic import build_mesh, read_ply, surface_normal_at, write_mesh_ply


def _grid(n=25, pitch=5.0):
    j, i = np.meshgrid(np.arange(n), np.arange(n))
    return np.column_stack([j.ravel() * pitch, i.ravel() * pitch])


def test_plane_mesh_normals_point_to_camera():
    uv = _grid()
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    # points of the plane n . (X - X0) = 0 along camera rays through a 25 x 25 pixel grid
    rays = np.column_stack([(uv - 60) / 600.0, np.ones(len(uv))])
    X0 = np.array([0.0, 0.0, 0.3])
    X = rays * ((X0 @ n_true) / (rays @ n_true))[:, None]
    mesh = build_mesh(X, uv)
    assert len(mesh.faces) == 2 * 24 * 24
    np.testing.assert_allclose(mesh.face_normals, np.tile(n_true, (len(mesh.faces), 1)),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(mesh.vertex_normals, np.tile(n_true, (len(X), 1)), atol=1e-9)


def test_cylinder_vertex_normals_are_radial_and_holes_are_not_bridged():
    uv = _grid(40)
    R = 0.08
    theta = (uv[:, 0] - 100) / 100 * 0.6
    y = (uv[:, 1] - 100) * 4e-4
    X = np.column_stack([R * np.sin(theta), y, 0.38 - R * np.cos(theta)])
    hole = np.hypot(uv[:, 0] - 100, uv[:, 1] - 100) < 20
    mesh = build_mesh(X[~hole], uv[~hole])
    radial = mesh.vertices.copy()
    radial[:, 1] = 0
    radial[:, 2] -= 0.38
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)  # outward, towards the camera
    cosang = np.einsum("ij,ij->i", mesh.vertex_normals, radial)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 1.0
    assert mesh.vertex_normals[:, 2].max() < 0  # facing the camera at the origin
    edges = np.linalg.norm(uv[~hole][mesh.faces[:, 0]] - uv[~hole][mesh.faces[:, 1]], axis=1)
    assert edges.max() <= 1.6 * 5.0


def test_surface_normal_at_rejects_hole_wall_points():
    rng = np.random.default_rng(1)
    n_true = np.array([0.1, 0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    e1 = np.cross(n_true, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    c = np.array([0.01, 0.0, 0.3])
    ab = rng.uniform(-0.015, 0.015, (2000, 2))
    P = c + ab[:, :1] * e1 + ab[:, 1:] * e2 + rng.normal(0, 3e-5, (2000, 1)) * n_true
    wall = c + rng.uniform(-0.004, 0.004, (150, 2)) @ np.stack([e1, e2]) - rng.uniform(
        0, 0.005, (150, 1)
    ) * n_true  # points down a hole's wall
    n, centre, rms = surface_normal_at(np.vstack([P, wall]), c, 0.012, viewpoint=np.zeros(3),
                                       inner_radius=0.0)  # fmt: skip
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 0.2
    assert rms < 1e-4
    assert abs((centre - c) @ n_true) < 5e-5
    with pytest.raises(ValueError, match="need >= 3"):
        surface_normal_at(P, c + 1.0, 0.001)


@pytest.mark.parametrize("binary", [True, False])
def test_mesh_ply_round_trip(tmp_path, binary):
    uv = _grid(6)
    X = np.column_stack([uv / 1000.0, np.full(len(uv), 0.3)])
    mesh = build_mesh(X, uv)
    path = write_mesh_ply(tmp_path / "m.ply", mesh, binary=binary)
    v, f = read_ply(path)
    np.testing.assert_allclose(np.column_stack([v["x"], v["y"], v["z"]]), X, rtol=1e-9)
    np.testing.assert_array_equal(f, mesh.faces)
    np.testing.assert_allclose(v["nz"], -1.0, atol=1e-6)


def test_mesh_errors():
    with pytest.raises(ValueError, match="at least 3"):
        build_mesh(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="uv"):
        build_mesh(np.zeros((4, 3)), np.zeros((3, 2)))
