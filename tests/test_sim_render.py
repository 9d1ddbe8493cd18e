"""The camera renderer's light transport, measured on a flat test wall: headlight only
(brightness linear in its power), inverse-square fall-off, incidence angle, specular
highlights, cast shadows, dust haze, sensor noise and the rock / mineral albedos.

Pixel values are turned back into scene radiance x by inverting the renderer's tone curve
v = 255 (1 - exp(-x))^(1/2.2), so ratios of x are ratios of the light reaching the camera."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.sim.config import SimConfig
from explorer.sim.deposits import Deposit
from explorer.sim.sensors import CameraRenderer, camera_model
from explorer.sim.trajectory import Route
from explorer.sim.world import World

# Optical frame (x right, y down, z forward) looking along world +x with z up.
R_LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
AXIS = np.array([1.0, 0.0, 0.0])


def _config(**kw) -> SimConfig:
    base = dict(
        camera_width=160,
        camera_height=120,
        camera_distortion_model="none",
        camera_distortion=[],
        pixel_noise=0.0,
        haze_per_m=0.0,
    )
    base.update(kw)
    return SimConfig(**base)


def _quad(centre, u, v, half_u: float, half_v: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid mesh of a rectangle centre + a u + b v, |a| <= half_u, |b| <= half_v."""
    a = np.linspace(-half_u, half_u, int(round(2 * half_u / step)) + 1)
    b = np.linspace(-half_v, half_v, int(round(2 * half_v / step)) + 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    verts = np.asarray(centre) + A.reshape(-1, 1) * np.asarray(u) + B.reshape(-1, 1) * np.asarray(v)
    n_b = b.size
    i, j = np.meshgrid(np.arange(a.size - 1), np.arange(n_b - 1), indexing="ij")
    k = (i * n_b + j).ravel()
    tris = np.concatenate([np.stack([k, k + n_b, k + 1], axis=1), np.stack([k + 1, k + n_b, k + n_b + 1], axis=1)])
    return verts, tris.astype(np.int32)


def _world(pieces, uniform_albedo: float | None = 0.3, specular: bool = True) -> World:
    verts, tris, offset = [], [], 0
    for v, t in pieces:
        verts.append(v)
        tris.append(t + offset)
        offset += v.shape[0]
    world = World(
        "test-wall",
        np.vstack(verts),
        np.vstack(tris),
        Route.from_polyline(np.array([[0.0, 0, 0], [1.0, 0, 0]])),
        seed=0,
    )
    # Flat shading normals (no bump texture) so that the incidence angle is the geometric one.
    tri = world.vertices[world.triangles]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(world.vertices)
    np.add.at(vn, world.triangles.ravel(), np.repeat(face_n, 3, axis=0))
    world.vertex_normals = (vn / np.linalg.norm(vn, axis=1, keepdims=True)).astype(np.float32)
    if uniform_albedo is not None:
        world.albedo = lambda points, ids, attr: np.full((points.shape[0], 3), uniform_albedo, dtype=np.float32)
    if not specular:
        world.specular = lambda ids: (np.zeros(ids.shape[0]), np.full(ids.shape[0], 18.0))
    return world


def _wall(x: float, half: float = 3.0, yaw_deg: float = 0.0):
    """A wall facing -x through (x, 0, 0), turned by yaw_deg about the vertical."""
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    return _quad([x, 0.0, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0], half, half, 0.1)


def _render(world: World, config: SimConfig, cam_x: float = 0.0, light_offset=(0.0, 0.0, 0.0), seed: int = 0):
    cam = camera_model(config)
    T = np.eye(4)
    T[:3, :3] = R_LOOK_X
    T[:3, 3] = [cam_x, 0.0, 0.0]
    frame = CameraRenderer(world, cam, config).render(
        T, T[:3, 3] + np.asarray(light_offset), AXIS, np.random.default_rng(seed)
    )
    return frame, cam, T


def _radiance(image: np.ndarray, config: SimConfig) -> np.ndarray:
    """Inverse tone curve: uint8 (H, W, 3) -> scene radiance x (H, W, 3) before exposure."""
    tone = np.clip(image.astype(np.float64) / 255.0, 0.0, 0.999)
    return -np.log(1.0 - tone**2.2) / config.exposure


def _hits(world: World, cam, T: np.ndarray):
    rays = cam.pixel_rays().reshape(-1, 3) @ T[:3, :3].T
    return world.cast(np.broadcast_to(T[:3, 3], rays.shape), rays), rays


def _mid(image: np.ndarray, lo: int = 30, hi: int = 235) -> np.ndarray:
    """Pixels whose every channel is far from black and from saturation (tone inversion is exact there)."""
    return ((image >= lo) & (image <= hi)).all(axis=2)


def test_inverse_square_falloff():
    """Moving camera and lamp from 2 m to 4 m from the wall along its normal doubles the
    distance of every pixel's surface point and keeps every angle: radiance / 4 everywhere."""
    cfg = _config()
    world = _world([_wall(4.0, half=6.0)])
    near, _, _ = _render(world, cfg, cam_x=2.0)
    far, _, _ = _render(world, cfg, cam_x=0.0)
    ok = _mid(near.image) & _mid(far.image)
    assert ok.sum() > 2000
    ratio = _radiance(near.image, cfg)[ok] / _radiance(far.image, cfg)[ok]
    assert np.median(ratio) == pytest.approx(4.0, rel=0.02)
    assert np.percentile(ratio, 5) > 3.7 and np.percentile(ratio, 95) < 4.3


def test_incidence_angle_cosine():
    """A wall turned by 60 degrees about the point the camera looks at receives cos(60) of the
    light (specular off): the measured ratio follows cos(incidence) / distance^2 per pixel."""
    cfg = _config()
    flat_w, tilt_w = _world([_wall(4.0)], specular=False), _world([_wall(4.0, yaw_deg=60.0)], specular=False)
    flat, cam, T = _render(flat_w, cfg)
    tilt, _, _ = _render(tilt_w, cfg)
    h_flat, rays = _hits(flat_w, cam, T)
    h_tilt, _ = _hits(tilt_w, cam, T)
    n_flat = np.array([-1.0, 0.0, 0.0])
    n_tilt = np.array([-np.cos(np.deg2rad(60.0)), -np.sin(np.deg2rad(60.0)), 0.0])
    ok = (_mid(flat.image) & _mid(tilt.image)).reshape(-1) & h_flat.valid & h_tilt.valid
    expected = np.full(ok.size, np.nan)
    expected[ok] = (-(rays[ok] @ n_tilt) / h_tilt.t[ok] ** 2) / (-(rays[ok] @ n_flat) / h_flat.t[ok] ** 2)
    assert ok.sum() > 500
    measured = (_radiance(tilt.image, cfg).reshape(-1, 3)[ok] / _radiance(flat.image, cfg).reshape(-1, 3)[ok]).mean(
        axis=1
    )
    np.testing.assert_allclose(np.median(measured / expected[ok]), 1.0, atol=0.02)
    # At the centre of the view the drop is about cos(60 degrees) = 0.5, not 1 (no cosine law).
    centre = (np.abs(h_tilt.points[:, 1]) < 0.05) & (np.abs(h_tilt.points[:, 2]) < 0.3)
    assert np.median(measured[centre[ok]]) == pytest.approx(0.5, rel=0.05)


def test_specular_highlight():
    """Facing the lamp (n.h = 1) the wall is brighter than its diffuse part by the Blinn-Phong
    highlight; turned away (n.h < 0.8) there is none."""
    cfg = _config()
    for yaw, brighter in ((0.0, True), (60.0, False)):
        shiny, _, _ = _render(_world([_wall(4.0, yaw_deg=yaw)]), cfg)
        matte, _, _ = _render(_world([_wall(4.0, yaw_deg=yaw)], specular=False), cfg)
        ok = np.zeros(shiny.labels.shape, dtype=bool)
        cx, cy = int(round(cfg.camera_width / 2)), int(round(cfg.camera_height / 2))
        ok[cy - 8 : cy + 8, cx - 8 : cx + 8] = True  # within ~8 degrees of the lamp's mirror direction when facing
        ok &= _mid(shiny.image, lo=15) & _mid(matte.image, lo=15)
        ratio = np.median(_radiance(shiny.image, cfg)[ok] / _radiance(matte.image, cfg)[ok])
        if brighter:
            assert ratio > 1.12  # rock ks = 0.06 on albedo 0.3: up to 1.2
        else:
            assert ratio == pytest.approx(1.0, abs=0.02)


def test_cast_shadows_follow_the_geometry():
    """A small board between the wall and a lamp 0.4 m above the camera casts a shadow: the
    wall pixels whose line to the lamp crosses the board are black, the others unchanged."""
    cfg = _config()
    board = _quad([1.5, 0.0, 0.3], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 0.2, 0.2, 0.05)
    lamp = (0.0, 0.0, 0.4)
    bare_w, board_w = _world([_wall(4.0)]), _world([_wall(4.0), board])
    bare, cam, T = _render(bare_w, cfg, light_offset=lamp)
    shaded, _, _ = _render(board_w, cfg, light_offset=lamp)
    hits, _ = _hits(board_w, cam, T)
    on_wall = hits.valid & (hits.points[:, 0] > 3.9)
    p = hits.points[on_wall]
    L = np.asarray(lamp)
    s = (1.5 - L[0]) / (p[:, 0] - L[0])
    q = L + s[:, None] * (p - L)
    in_shadow = (np.abs(q[:, 1]) < 0.2) & (np.abs(q[:, 2] - 0.3) < 0.2)
    assert in_shadow.sum() > 100
    dark = (shaded.image.reshape(-1, 3)[on_wall] == 0).all(axis=1)
    assert dark[in_shadow].mean() > 0.95 and dark[~in_shadow].mean() < 0.01, (
        dark[in_shadow].mean(),
        dark[~in_shadow].mean(),
    )
    assert (bare.image.reshape(-1, 3)[on_wall][in_shadow] > 40).all()  # lit without the board
    lit = ~in_shadow
    same = lit & ~dark
    assert (
        np.abs(shaded.image.reshape(-1, 3)[on_wall][same].astype(int) - bare.image.reshape(-1, 3)[on_wall][same]).max()
        <= 1
    )


def test_headlight_is_the_only_light():
    """Halving the headlight halves the radiance of every pixel, dust glow included: there is no
    ambient or other light (rock texture and haze on)."""
    cfg = _config(haze_per_m=0.035)
    world = _world([_wall(4.0, half=2.0)], uniform_albedo=None)
    full, _, _ = _render(world, cfg)
    half, _, _ = _render(world, cfg.model_copy(update={"headlight_power": cfg.headlight_power / 2}))
    ok = _mid(full.image, lo=40) & _mid(half.image, lo=25)
    assert ok.sum() > 2000
    ratio = _radiance(half.image, cfg)[ok] / _radiance(full.image, cfg)[ok]
    assert np.median(ratio) == pytest.approx(0.5, rel=0.03)
    assert np.percentile(ratio, 2) > 0.44 and np.percentile(ratio, 98) < 0.56


def test_dust_haze_dims_the_wall_and_glows():
    """Dust between camera and wall: extinction along the view ray and back-scattered headlight
    (a veil) flatten the wall's contrast, and rays that hit nothing show the glowing dust
    instead of black."""
    cfg_clear, cfg_dusty = _config(), _config(haze_per_m=0.1)
    world = _world([_wall(4.0, half=2.0)])
    clear, cam, T = _render(world, cfg_clear)
    dusty, _, _ = _render(world, cfg_dusty)
    hits, _ = _hits(world, cam, T)
    miss = ~hits.valid.reshape(cam.height, cam.width)
    assert miss.sum() > 500
    assert (clear.image[miss] == 0).all() and (dusty.image[miss] > 10).all()
    wall = _mid(clear.image) & ~miss
    x_clear, x_dusty = (
        _radiance(clear.image, cfg_clear)[wall].mean(axis=1),
        _radiance(dusty.image, cfg_dusty)[wall].mean(axis=1),
    )
    spread = lambda x: np.percentile(x, 95) - np.percentile(x, 5)  # noqa: E731
    # The wall is 4-5.6 m away: exp(-0.1 t) keeps 0.57-0.67 of its contrast.
    assert 0.5 < spread(x_dusty) / spread(x_clear) < 0.72


def test_sensor_noise_is_random_and_signal_dependent():
    cfg = _config(pixel_noise=0.012)
    world = _world([_wall(4.0)], uniform_albedo=None)
    a, _, _ = _render(world, cfg, seed=1)
    b, _, _ = _render(world, cfg, seed=2)
    again, _, _ = _render(world, cfg, seed=1)
    np.testing.assert_array_equal(a.image, again.image)
    diff = a.image.astype(float) - b.image.astype(float)
    assert 1.5 < diff.std() < 10.0  # a few digital numbers, not a blank or a garbled image


def test_rock_texture_and_mineral_colours():
    """Rock is textured grey-brown; an iron vein is a dark red-brown band and a magnesite patch
    near-white on the same wall. Albedo per pixel = radiance / radiance of a uniform grey wall
    (same lamp, same geometry), so the lamp's fall-off cancels."""
    cfg = _config()
    world = _world([_wall(3.0)], uniform_albedo=None, specular=False)
    n, up, side = np.array([-1.0, 0, 0]), np.array([0.0, 0, 1]), np.array([0.0, 1, 0])
    vein = Deposit(
        id=1,
        mineral="iron",
        center=np.array([3.0, 0.6, 0.0]),
        normal=n,
        t1=up,
        t2=np.cross(n, up),
        length=2.0,
        width=0.25,
    )
    patch = Deposit(
        id=2,
        mineral="magnesite",
        center=np.array([3.0, -0.8, 0.0]),
        normal=n,
        t1=side,
        t2=np.cross(n, side),
        radius=0.4,
        harmonics=np.zeros((3, 2)),
    )
    world.set_deposits([vein, patch])
    frame, _, _ = _render(world, cfg)
    grey, _, _ = _render(_world([_wall(3.0)], uniform_albedo=0.33, specular=False), cfg)
    ok = _mid(grey.image, lo=20)
    albedo = 0.33 * _radiance(frame.image, cfg) / np.maximum(_radiance(grey.image, cfg), 1e-9)
    rock, iron, mag = ok & (frame.labels == 0), ok & (frame.labels == 1), ok & (frame.labels == 2)
    assert rock.sum() > 2000 and iron.sum() > 100 and mag.sum() > 200
    # Texture: the rock's albedo varies from pixel to pixel (tone, strata, mottle, grain).
    rock_a = albedo[rock].mean(axis=1)
    assert rock_a.std() > 0.1 * rock_a.mean()
    mean = {"rock": albedo[rock].mean(axis=0), "iron": albedo[iron].mean(axis=0), "mag": albedo[mag].mean(axis=0)}
    r, g, b = mean["iron"]
    assert r > 1.8 * g and g > b  # red-brown
    assert (
        mean["iron"].sum() < 0.6 * mean["rock"].sum() and mean["rock"].sum() < 0.6 * mean["mag"].sum()
    )  # high contrast both ways
    assert mean["mag"].min() > 0.9 * mean["mag"].max() and mean["mag"].mean() > 0.75  # white, not tinted
