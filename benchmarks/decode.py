"""Frame decode throughput of one worker: read a 720p frame and resize it to the training size.

    python benchmarks/decode.py [--n 200]

Compares PNG and JPEG (quality 95) sources, full decode + INTER_AREA resize vs. OpenCV's
reduced-resolution JPEG decode (IMREAD_REDUCED_COLOR_2), which is what makes a one-off
conversion of SlowTV's PNG frames to JPEG pay off.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from kbr.data.synthetic.scene import random_scene
from kbr.data.synthetic.trajectory import random_trajectory


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    args = ap.parse_args()
    cv2.setNumThreads(0)
    rng = np.random.default_rng(0)
    scene = random_scene(rng, "natural", 10)
    pose = random_trajectory(rng, "natural", 1)[0]
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    rgb, _ = scene.render(K, pose, 720, 1280)
    img = (rgb[..., ::-1] * 255).astype(np.uint8)
    with tempfile.TemporaryDirectory() as d:
        png, jpg = Path(d) / "f.png", Path(d) / "f.jpg"
        cv2.imwrite(str(png), img)
        cv2.imwrite(str(jpg), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cases = [("png full + resize", png, cv2.IMREAD_COLOR), ("jpeg full + resize", jpg, cv2.IMREAD_COLOR),
                 ("jpeg reduced/2 + resize", jpg, cv2.IMREAD_REDUCED_COLOR_2)]
        for name, path, flag in cases:
            t = time.perf_counter()
            for _ in range(args.n):
                x = cv2.imread(str(path), flag)
                cv2.resize(x, (640, 384), interpolation=cv2.INTER_AREA)
            dt = (time.perf_counter() - t) / args.n
            print(f"{name:<26} {1 / dt:7.1f} frames/s per worker ({1000 * dt:.1f} ms/frame; "
                  f"{1 / (3 * dt):.1f} samples/s with 3 frames per sample)")


if __name__ == "__main__":
    main()
