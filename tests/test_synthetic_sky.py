"""The embedded worlds' sky is textured and at infinity (a function of the ray direction only)."""
import numpy as np
import pytest
import torch

from kbr.data.synthetic.scene import Scene, random_scene
from kbr.data.synthetic.trajectory import euler_to_matrix
from kbr.geometry import warp_image
from kbr.losses import photometric_loss

H, W = 48, 80


def _K(f=40.0):
    return np.array([[f, 0, 41.0, 0], [0, f * 1.01, 22.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _pose(yaw, pitch, roll, xyz):
    P = np.eye(4)
    P[:3, :3] = euler_to_matrix(np.deg2rad(yaw), np.deg2rad(pitch), np.deg2rad(roll))
    P[:3, 3] = xyz
    return P


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a)).float()


@pytest.mark.parametrize("kind", ["natural", "driving"])
def test_sky_is_textured_and_keeps_depth_zero(kind):
    stds = []
    for seed in range(4):
        scene = random_scene(np.random.default_rng(seed), kind, 10)
        open_sky = Scene(ground=scene.ground, sky=scene.sky)      # no objects: lots of sky
        rgb, depth = open_sky.render(_K(), _pose(0, -12, 0, (0, -1.5, 0)), H, W)
        sky = depth == 0
        assert sky.mean() > 0.25 and np.isfinite(rgb).all() and (rgb >= 0).all() and (rgb <= 1).all()
        stds.append(rgb[sky].std(0).mean())
    # Clouds: clearly more variation than the old plain gradient (std about 0.02 over such a view).
    assert min(stds) > 0.04, stds


def test_sky_has_no_parallax_under_translation():
    scene = random_scene(np.random.default_rng(1), "natural", 10)
    a_rgb, a_d = scene.render(_K(), _pose(4, -8, 1, (0.0, -1.5, 0.0)), H, W)
    b_rgb, b_d = scene.render(_K(), _pose(4, -8, 1, (1.5, -1.2, 3.0)), H, W)
    both = (a_d == 0) & (b_d == 0)
    assert both.mean() > 0.1
    assert np.abs(a_rgb[both] - b_rgb[both]).max() < 1e-9


def test_sky_warps_as_infinitely_far_with_the_true_pose():
    """Warping the support with the true pose and K reproduces the target's sky when sky pixels are
    given a huge depth, and not when they are given a small one, nor without warping."""
    scene = random_scene(np.random.default_rng(2), "natural", 10)
    scene = Scene(ground=scene.ground, sky=scene.sky)
    K = _K()
    tgt_pose = _pose(0, -15, 0, (0.0, -1.5, 0.0))
    sup_pose = _pose(6, -11, 2, (1.2, -1.6, 1.0))        # rotation and translation
    tgt, d_tgt = scene.render(K, tgt_pose, H, W)
    sup, d_sup = scene.render(K, sup_pose, H, W)
    T = np.linalg.inv(sup_pose) @ tgt_pose                # target camera -> support camera
    tgt_t, sup_t = _t(tgt).permute(2, 0, 1)[None], _t(sup).permute(2, 0, 1)[None]
    Kt, Tt = _t(K)[None], _t(T)[None]
    sky = _t(d_tgt == 0)[None, None].bool()
    # Sky pixels away from the horizon: SSIM's 3x3 windows there see (aliased, far) ground.
    inner = -torch.nn.functional.max_pool2d(-sky.float(), 5, 1, 2) > 0.5
    sup_sky = _t(d_sup == 0)[None, None]

    def err(sky_depth):
        d = _t(d_tgt)[None, None]
        d[sky] = sky_depth
        warped, valid = warp_image(sup_t, d, Kt, Tt, convention="corrected")
        lands_in_sky, _ = warp_image(sup_sky, d, Kt, Tt, convention="corrected")
        # Pixels that see sky in the target and (warped) in the support.
        m = inner & valid.bool() & (lands_in_sky > 0.999)
        return photometric_loss(warped, tgt_t)[m].mean().item(), int(m.sum())

    far, n_far = err(1e4)
    near, n_near = err(2.0)
    ident = photometric_loss(sup_t, tgt_t)[inner & (sup_sky > 0.5)].mean().item()
    assert n_far > 200 and n_near > 100, (n_far, n_near)
    assert far < 0.01, far
    assert near > 4 * far and near > 0.1, (near, far)
    # The sky moves under rotation as far points do: not warping at all is wrong too (a plain
    # gradient sky gives about 0.003 here, so the automask hides it from the loss).
    assert ident > 4 * far and ident > 0.05, (ident, far)


@pytest.mark.parametrize("kind", ["natural", "driving"])
def test_camera_sway_rotates_between_frames_and_keeps_the_path(kind):
    """Version 7's sway: the same positions (its own random stream), and consecutive frames turn by
    about a degree at the steepest, enough to move the sky at infinity by pixels: driving without
    sway turns by a tenth or two of a degree, under half a pixel at the demo size: the sky stays still and is
    automasked whatever its depth."""
    from kbr.data.synthetic.trajectory import random_trajectory

    def turn_deg(P):   # rotation angle between consecutive camera orientations
        R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
        return np.rad2deg(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))

    plain = random_trajectory(np.random.default_rng(5), kind, 200)
    sway = random_trajectory(np.random.default_rng(5), kind, 200, np.random.default_rng([5, 7]))
    assert np.array_equal(plain[:, :3, 3], sway[:, :3, 3])
    base, swayed = turn_deg(plain), turn_deg(sway)
    assert 0.5 < np.percentile(swayed, 90) < 2.0, np.percentile(swayed, 90)
    assert np.median(swayed) > 1.5 * np.median(base)
    if kind == "driving":
        assert np.percentile(base, 90) < 0.25
    # And the sky moves: consecutive frames of an open-sky world differ on the sky (no parallax at
    # infinity, so only the rotation can do it), by well more than the rendering noise of zero.
    scene = random_scene(np.random.default_rng(3), kind, 10)
    open_sky = Scene(ground=scene.ground, sky=scene.sky)
    i = int(np.argmax(swayed))
    a, da = open_sky.render(_K(), sway[i], H, W)
    b, db = open_sky.render(_K(), sway[i + 1], H, W)
    both = (da == 0) & (db == 0)
    assert both.mean() > 0.1 and np.abs(a[both] - b[both]).mean() > 5e-3


def test_objects_behind_the_camera_are_culled_without_changing_the_render():
    """Boxes, rocks and trunks wholly behind the camera plane are skipped (kbr.data.synthetic.scene's
    culling); the frame is the same as that of the world without them, and an object straddling the
    camera plane is still drawn."""
    import copy

    scene = random_scene(np.random.default_rng(3), "natural", 60.0)
    pose = _pose(0, 0, 0, (0.0, -1.5, 30.0))
    rgb, depth = scene.render(_K(), pose, H, W)

    def ahead(lo, hi):
        return hi[2] > 30.0 - 1e-3
    front = copy.copy(scene)
    front.boxes = [b for b in scene.boxes if ahead(b[0], b[1])]
    front.spheres = [s for s in scene.spheres if ahead(s[0] - s[1], s[0] + s[1])]
    front.cylinders = [c for c in scene.cylinders if ahead(None, np.array([0, 0, c[0][1] + c[1]]))]
    dropped = (len(scene.boxes) + len(scene.spheres) + len(scene.cylinders)
               - len(front.boxes) - len(front.spheres) - len(front.cylinders))
    assert dropped > 10
    rgb2, depth2 = front.render(_K(), pose, H, W)
    np.testing.assert_array_equal(rgb, rgb2)
    np.testing.assert_array_equal(depth, depth2)

    straddling = copy.copy(front)
    straddling.boxes = front.boxes + [(np.array([0.5, -3.0, 25.0]), np.array([2.5, 0.0, 34.0]), scene.ground)]
    _, depth3 = straddling.render(_K(), pose, H, W)
    assert ((depth3 > 0) & (depth3 < 4.0) & (depth3 != depth)).sum() > 20
