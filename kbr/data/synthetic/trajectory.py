"""Camera paths for the procedural scenes: a hand-held walk or steady driving at 10 fps, with an
optional sway (``kbr.data.synthetic.scene`` renders them)."""
from __future__ import annotations

import numpy as np


def euler_to_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation for yaw (about y), pitch (about x, positive looks down), roll (about z)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def camera_sway(rng: np.random.Generator, kind: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fast yaw and pitch oscillations (radians) added to a trajectory: a car's body sway and turns
    of the road, a walker's head and hand shake; about 1 degree per frame at their steepest.

    Under pure translation the sky at infinity does not move, so the unwarped support matches it
    exactly and automasking drops it from the loss whatever its predicted depth: a sky the network
    has put near is never corrected. Rotation moves the sky between frames, the identity loss
    loses there, and the warp (translation parallax: none only at infinity) decides its depth.
    """
    if kind == "driving":
        amp_yaw, per_yaw = rng.uniform(1.0, 2.5), rng.uniform(8, 16)
        amp_pitch, per_pitch = rng.uniform(0.3, 0.8), rng.uniform(6, 12)
    else:
        amp_yaw, per_yaw = rng.uniform(0.5, 1.5), rng.uniform(5, 10)
        amp_pitch, per_pitch = rng.uniform(0.5, 1.2), rng.uniform(5, 9)
    yaw = np.deg2rad(amp_yaw) * np.sin(2 * np.pi * t / per_yaw + rng.uniform(0, 2 * np.pi))
    pitch = np.deg2rad(amp_pitch) * np.sin(2 * np.pi * t / per_pitch + rng.uniform(0, 2 * np.pi))
    return yaw, pitch


def random_trajectory(rng: np.random.Generator, kind: str, n_frames: int,
                      sway_rng: np.random.Generator | None = None) -> np.ndarray:
    """Smooth camera-to-world poses (n_frames, 4, 4) at 10 fps: hand-held walk or steady driving,
    with ``camera_sway`` drawn from ``sway_rng`` when given (its own stream: the same worlds and
    paths with or without it)."""
    t = np.arange(n_frames, dtype=np.float64)
    if kind == "driving":
        speed = rng.uniform(0.6, 1.2)
        height = rng.uniform(1.4, 1.8)
        x = rng.uniform(-1.5, 1.5) + 0.2 * np.sin(2 * np.pi * t / rng.uniform(80, 200))
        y = -height + 0.01 * np.sin(2 * np.pi * t / 7)
        yaw = np.deg2rad(1.0) * np.sin(2 * np.pi * t / rng.uniform(60, 150) + rng.uniform(0, 6))
        pitch = np.deg2rad(rng.uniform(-1, 3)) + np.deg2rad(0.3) * np.sin(2 * np.pi * t / 13)
        roll = np.deg2rad(0.3) * np.sin(2 * np.pi * t / 31)
    else:
        speed = rng.uniform(0.10, 0.2)
        height = rng.uniform(1.3, 1.8)
        x = 0.25 * np.sin(2 * np.pi * t / rng.uniform(40, 90) + rng.uniform(0, 6))
        y = -height + 0.03 * np.sin(2 * np.pi * t / rng.uniform(5, 8))
        yaw = np.deg2rad(rng.uniform(3, 8)) * np.sin(2 * np.pi * t / rng.uniform(30, 80) + rng.uniform(0, 6))
        pitch = np.deg2rad(rng.uniform(-2, 10)) + np.deg2rad(rng.uniform(1, 4)) * np.sin(2 * np.pi * t / rng.uniform(20, 50))
        roll = np.deg2rad(rng.uniform(0.5, 3)) * np.sin(2 * np.pi * t / rng.uniform(25, 60))
    z = speed * t
    if sway_rng is not None:
        d_yaw, d_pitch = camera_sway(sway_rng, kind, t)
        yaw, pitch = yaw + d_yaw, pitch + d_pitch
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for i in range(n_frames):
        poses[i, :3, :3] = euler_to_matrix(yaw[i], pitch[i], roll[i])
        poses[i, :3, 3] = (x[i], y[i], z[i])
    return poses
