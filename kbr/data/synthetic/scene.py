"""Procedural 3-D scenes rendered by exact ray casting in numpy.

Worlds are built from a ground plane, optional side walls, boxes, spheres and vertical cylinders,
each with a solid (3-D) procedural texture, so a surface point has the same colour from every
viewpoint and the photometric loss between frames is informative. Camera axes: x right, y down,
z forward; the ground is the plane y = 0 and cameras sit at negative y.

The sky is at infinity: its colour (gradient, sun halo, clouds) is a function of the world ray
direction only, so it shows no parallax under translation and moves exactly as infinitely far
points under rotation. Its ground-truth depth stays 0 (invalid), as in real datasets.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SKY_TOP = np.array([0.35, 0.55, 0.90])
SKY_HORIZON = np.array([0.80, 0.87, 0.95])
SUN = np.array([0.4, -0.8, 0.45]) / np.linalg.norm([0.4, -0.8, 0.45])

PALETTES = {
    "ground": [(0.35, 0.45, 0.20), (0.50, 0.40, 0.28), (0.45, 0.45, 0.42), (0.55, 0.50, 0.35)],
    "wall": [(0.60, 0.45, 0.35), (0.55, 0.55, 0.55), (0.70, 0.62, 0.45), (0.40, 0.35, 0.30)],
    "object": [(0.70, 0.20, 0.15), (0.20, 0.45, 0.70), (0.85, 0.75, 0.30), (0.30, 0.60, 0.30),
               (0.55, 0.30, 0.60), (0.80, 0.50, 0.20), (0.25, 0.25, 0.25), (0.85, 0.85, 0.80)],
    "tree": [(0.35, 0.25, 0.15), (0.25, 0.40, 0.18), (0.45, 0.35, 0.22)],
}


@dataclass
class Texture:
    """Sum of random 3-D sinusoids: colour = base * (1 + contrast * noise) with per-channel mixing.

    ``shade`` attenuates each octave by its frequency times the pixel footprint, a cheap analytic
    anti-aliasing that keeps distant surfaces from flickering between frames.
    """

    base: np.ndarray
    freqs: np.ndarray      # (O, 3) angular frequency vectors (rad / m)
    phases: np.ndarray     # (O,)
    amps: np.ndarray       # (O,)
    mix: np.ndarray        # (O, 3) per-channel weights
    contrast: float = 0.45

    @staticmethod
    def random(rng: np.random.Generator, base, n_octaves: int = 8, fmin: float = 0.4, fmax: float = 14.0,
               contrast: float = 0.45, waves_per_octave: int = 2) -> "Texture":
        # Several randomly oriented waves per octave: an aperiodic, noise-like pattern. Strongly
        # periodic textures would give the photometric loss many equally good matches.
        mags = np.repeat(np.geomspace(fmin, fmax, n_octaves), waves_per_octave)
        n = len(mags)
        mags = mags * 2 * np.pi * rng.uniform(0.7, 1.4, n)
        dirs = rng.normal(size=(n, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        amps = mags ** -0.05
        amps /= amps.sum() / 1.6
        mix = 1 + 0.35 * rng.normal(size=(n, 3))
        return Texture(np.asarray(base, float) * rng.uniform(0.85, 1.15, 3), dirs * mags[:, None],
                       rng.uniform(0, 2 * np.pi, n), amps, mix, contrast)

    def shade(self, p: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Colour (N, 3) at world points p (N, 3) seen with a pixel footprint (N,) in metres."""
        arg = p @ self.freqs.T + self.phases                      # (N, O)
        mag = np.linalg.norm(self.freqs, axis=1)                  # (O,)
        atten = np.exp(-0.5 * (footprint[:, None] * mag[None] / 1.5) ** 2)
        wave = np.sin(arg) * atten * self.amps
        noise = wave @ self.mix                                   # (N, 3)
        # Irregular two-tone patches (the sign of the low/mid octaves) add sharp, aperiodic edges.
        mid = wave[:, : wave.shape[1] // 2].sum(1)
        sharp = np.sign(mid) * atten[:, wave.shape[1] // 2] * 0.3
        return np.clip(self.base * (1 + self.contrast * 2.2 * (noise + sharp[:, None])), 0, 1)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


@dataclass
class Sky:
    """A cloudy sky at infinity: colour is a function of the world ray direction only.

    Clouds live on a virtual layer: a unit direction d (elevation e = -d_y) maps to the layer
    coordinates q = (d_x, d_z) / (e + ``flatten``), which compresses clouds towards the horizon
    as real cloud layers are. The cloud density is a thresholded sum of randomly oriented 2-D
    sinusoids of q (several per octave, jittered magnitudes: aperiodic, no repeated pattern), each
    attenuated by its frequency times the pixel's footprint on the layer (analytic anti-aliasing,
    as Texture.shade). A second noise shades the clouds (darker undersides); a halo brightens the
    sky towards the sun; clouds fade into haze just above the horizon.
    """

    top: np.ndarray
    horizon: np.ndarray
    sun: np.ndarray            # (3,) unit direction towards the sun (world, y down)
    freqs: np.ndarray          # (O, 2) angular frequencies on the cloud layer
    phases: np.ndarray         # (O,)
    amps: np.ndarray           # (O,)
    shade_phases: np.ndarray   # (O,) the cloud-shading noise: the same waves, other phases
    coverage: float = 0.0      # density threshold (noise has unit standard deviation)
    softness: float = 0.5
    cloud_opacity: float = 0.9
    flatten: float = 0.12
    haze: float = 0.05         # elevation (sin) over which clouds fade into the horizon haze

    @staticmethod
    def random(rng: np.random.Generator, sun: np.ndarray = None, n_octaves: int = 6,
               fmin: float = 1.2, fmax: float = 40.0, waves_per_octave: int = 4) -> "Sky":
        mags = np.repeat(np.geomspace(fmin, fmax, n_octaves), waves_per_octave)
        n = len(mags)
        mags = mags * rng.uniform(0.7, 1.4, n)
        ang = rng.uniform(0, 2 * np.pi, n)
        freqs = np.stack([np.cos(ang), np.sin(ang)], 1) * mags[:, None]
        amps = mags ** -0.8
        amps /= np.sqrt((amps ** 2).sum() / 2)        # unit standard deviation of the sum
        top = np.array([0.30, 0.50, 0.88]) * rng.uniform(0.85, 1.1, 3)
        horizon = np.array([0.80, 0.86, 0.93]) * rng.uniform(0.93, 1.05, 3)
        sun = SUN if sun is None else np.asarray(sun, float) / np.linalg.norm(sun)
        # Sharp cloud edges (small softness) and shaded interiors (version 6): at infinity they are
        # what tells the photometric loss that the sky is far (benchmarks/learning.py sky_farther).
        return Sky(top.clip(0, 1), horizon.clip(0, 1), sun, freqs, rng.uniform(0, 2 * np.pi, n), amps,
                   rng.uniform(0, 2 * np.pi, n), coverage=rng.uniform(-0.6, 0.3), softness=rng.uniform(0.08, 0.2),
                   cloud_opacity=rng.uniform(0.75, 0.95))

    def shade(self, d: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Colour (N, 3) of world directions d (N, 3, any length) seen with an angular pixel
        footprint (N,) in radians."""
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        elev = np.clip(-d[:, 1], 0, 1)
        s = elev + self.flatten
        q = d[:, [0, 2]] / s[:, None]
        # Footprint on the layer: |dq/d(angle)| <= 1 / s**2 (radial), 1 / s (tangential).
        fp = footprint / s ** 2
        mag = np.linalg.norm(self.freqs, axis=1)
        atten = np.exp(-0.5 * (fp[:, None] * mag[None] / 1.5) ** 2) * self.amps
        arg = q @ self.freqs.T
        density = (np.sin(arg + self.phases) * atten).sum(1)
        shading = (np.sin(arg + self.shade_phases) * atten).sum(1)
        cloud = _smoothstep(self.coverage - self.softness, self.coverage + self.softness, density)
        cloud *= self.cloud_opacity * _smoothstep(0.0, self.haze, elev)
        g = np.sqrt(elev)[:, None]
        sky = self.horizon * (1 - g) + self.top * g
        cos_sun = d @ self.sun
        halo = 0.35 * np.exp((cos_sun - 1) / 0.12) + 0.25 * np.exp((cos_sun - 1) / 0.004)
        sky = sky + halo[:, None] * np.array([1.0, 0.95, 0.8])
        lit = 0.5 + 0.5 * np.clip(cos_sun, 0, 1)
        grey = (0.74 + 0.22 * np.tanh(shading) + 0.15 * lit)[:, None] * np.array([1.0, 0.98, 0.96])
        return (sky * (1 - cloud[:, None]) + grey * cloud[:, None]).clip(0, 1)


@dataclass
class Scene:
    ground: Texture
    sky: Sky | None = None   # None: the plain gradient of versions <= 4 (no texture)
    walls: list[tuple[float, float, Texture]] = field(default_factory=list)   # (x, height, tex)
    boxes: list[tuple[np.ndarray, np.ndarray, Texture]] = field(default_factory=list)  # (lo, hi, tex)
    spheres: list[tuple[np.ndarray, float, Texture]] = field(default_factory=list)
    cylinders: list[tuple[np.ndarray, float, float, Texture]] = field(default_factory=list)  # (xz, r, h, tex)

    def render(self, K: np.ndarray, cam_to_world: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB (h, w, 3) float in [0, 1] and z-depth (h, w), 0 where a ray sees only sky."""
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
        d_cam = np.linalg.inv(K[:3, :3]) @ pix                    # z = 1, so ray t == z-depth
        R, o = cam_to_world[:3, :3], cam_to_world[:3, 3]
        d = (R @ d_cam).T                                         # (N, 3)
        n = d.shape[0]
        t_best = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        tex_id = np.full(n, -1)
        textures: list[Texture] = []

        def offer(t, nrm, tex, idx=None):
            cur = t_best if idx is None else t_best[idx]
            better = (t > 1e-4) & (t < cur)
            if not better.any():
                return
            sel = better if idx is None else idx[better]
            t_best[sel] = t[better]
            normal[sel] = nrm[better] if nrm.ndim == 2 else nrm
            textures.append(tex)
            tex_id[sel] = len(textures) - 1

        Rt = R.T
        cols, rows = np.arange(w), np.arange(h)

        def candidates(lo, hi):
            """Pixels whose rays may hit the world box [lo, hi]: the bounding rectangle of its
            projected corners (exact culling: a convex box in front of the camera projects inside
            it). None means every pixel (the box straddles the camera plane); none when it lies
            wholly behind it (a hit at ray parameter t > 1e-4 has camera depth t)."""
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            cam = (corners - o) @ Rt.T
            if (cam[:, 2] <= 1e-6).all():
                return np.empty(0, int)
            if (cam[:, 2] <= 1e-6).any():
                return None
            uv = cam[:, :2] / cam[:, 2:] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
            u0, v0 = np.floor(uv.min(0)).astype(int) - 1
            u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1)
            if u0 > u1 or v0 > v1:
                return np.empty(0, int)
            return (rows[v0:v1 + 1, None] * w + cols[None, u0:u1 + 1]).ravel()

        with np.errstate(divide="ignore", invalid="ignore"):
            # Ground plane y = 0.
            t = np.where(d[:, 1] > 1e-9, -o[1] / d[:, 1], np.inf)
            offer(t, np.array([0.0, -1.0, 0.0]), self.ground)
            for wx, wh, tex in self.walls:
                t = (wx - o[0]) / d[:, 0]
                y = o[1] + t * d[:, 1]
                t = np.where((y <= 0) & (y >= -wh), t, np.inf)
                offer(t, np.array([-np.sign(wx), 0.0, 0.0]), tex)
            for lo, hi, tex in self.boxes:
                idx = candidates(lo, hi)
                dd = d if idx is None else d[idx]
                if len(dd) == 0:
                    continue
                t1, t2 = (lo - o) / dd, (hi - o) / dd
                tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
                t_near, axis = tmin.max(1), tmin.argmax(1)
                t_far = tmax.min(1)
                t = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
                m = np.arange(len(dd))
                nrm = np.zeros((len(dd), 3))
                nrm[m, axis] = -np.sign(dd[m, axis])
                offer(t, nrm, tex, idx)
            for c, r, tex in self.spheres:
                idx = candidates(c - r, c + r)
                dd = d if idx is None else d[idx]
                if len(dd) == 0:
                    continue
                oc = o - c
                b = dd @ oc
                a = (dd * dd).sum(1)
                disc = b * b - a * ((oc * oc).sum() - r * r)
                t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
                p = o + t[:, None] * dd
                offer(t, (p - c) / r, tex, idx)
            for xz, r, ch, tex in self.cylinders:
                idx = candidates(np.array([xz[0] - r, -ch, xz[1] - r]), np.array([xz[0] + r, 0.0, xz[1] + r]))
                dd = d if idx is None else d[idx]
                if len(dd) == 0:
                    continue
                ox, oz = o[0] - xz[0], o[2] - xz[1]
                a = dd[:, 0] ** 2 + dd[:, 2] ** 2
                b = dd[:, 0] * ox + dd[:, 2] * oz
                disc = b * b - a * (ox * ox + oz * oz - r * r)
                t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
                y = o[1] + t * dd[:, 1]
                t = np.where((y <= 0) & (y >= -ch), t, np.inf)
                p = o + t[:, None] * dd
                nrm = np.stack([p[:, 0] - xz[0], np.zeros(len(dd)), p[:, 2] - xz[1]], 1) / r
                offer(t, nrm, tex, idx)

        hit = np.isfinite(t_best)
        rgb = np.empty((n, 3))
        # Sky colour depends on the ray direction only: consistent under any camera motion.
        if self.sky is None:
            elev = np.clip(-d[:, 1] / np.linalg.norm(d, axis=1), 0, 1)[:, None]
            rgb[:] = SKY_HORIZON * (1 - elev) + SKY_TOP * elev
        elif (~hit).any():
            # Angular size of a pixel: 1 / (f |d_cam|) radians (d_cam has z = 1).
            ds = d[~hit]
            rgb[~hit] = self.sky.shade(ds, 1.0 / (K[0, 0] * np.linalg.norm(ds, axis=1)))
        if hit.any():
            t = t_best[hit]
            p = o + t[:, None] * d[hit]
            dn = d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
            cos = np.abs((normal[hit] * dn).sum(1)).clip(0.15, 1)
            footprint = t * np.linalg.norm(d[hit], axis=1) / (K[0, 0] * cos)
            col = np.empty((len(t), 3))
            ids = tex_id[hit]
            for i in np.unique(ids):
                sel = ids == i
                col[sel] = textures[i].shade(p[sel], footprint[sel])
            light = 0.45 + 0.55 * np.clip(normal[hit] @ SUN, 0, 1)
            rgb[hit] = col * light[:, None]
        depth = np.where(hit, t_best, 0.0)
        return rgb.reshape(h, w, 3).clip(0, 1), depth.reshape(h, w)


def random_scene(rng: np.random.Generator, kind: str, length: float) -> Scene:
    """A world along the +z axis, ``length`` metres of path plus look-ahead.

    ``kind`` is 'natural' (hiking: trees, rocks, boulders, some canyon walls) or 'driving'
    (a road corridor with buildings, poles and vehicles-like boxes).
    """
    def tex(group, **kw):
        pal = PALETTES[group]
        return Texture.random(rng, pal[rng.integers(len(pal))], **kw)

    scene = Scene(ground=tex("ground", fmin=0.3, fmax=10.0))
    z_end = length + 70
    if kind == "driving":
        for side in (-1, 1):
            x = side * rng.uniform(6, 10)
            if rng.random() < 0.5:
                scene.walls.append((x + side * 6, rng.uniform(6, 15), tex("wall", fmin=0.2, fmax=6.0)))
            z = -10.0
            while z < z_end:
                dz = rng.uniform(5, 16)
                depth = rng.uniform(4, 10)
                x0 = x + side * rng.uniform(0, 3)
                lo = np.array([min(x0, x0 + side * depth), -rng.uniform(3, 14), z])
                hi = np.array([max(x0, x0 + side * depth), 0.0, z + dz])
                scene.boxes.append((lo, hi, tex("wall", fmin=0.2, fmax=6.0)))
                z += dz + rng.uniform(1, 8)
            for z in np.arange(-5, z_end, rng.uniform(10, 20)):
                scene.cylinders.append((np.array([side * rng.uniform(4.5, 5.5), z]), 0.15, rng.uniform(4, 7),
                                        tex("object", fmin=2.0, fmax=20.0)))
        z = rng.uniform(5, 20)
        while z < z_end:   # parked or leading "vehicles"
            x = rng.choice([-1, 1]) * rng.uniform(2.5, 4.5)
            size = np.array([rng.uniform(1.6, 2.0), rng.uniform(1.3, 1.8), rng.uniform(3.5, 5)])
            lo = np.array([x - size[0] / 2, -size[1], z])
            scene.boxes.append((lo, lo + size * np.array([1, 0, 1]) + np.array([0, size[1], 0]),
                                tex("object", fmin=0.8, fmax=12.0)))
            z += rng.uniform(6, 25)
    else:
        if rng.random() < 0.5:   # canyon / forest-edge walls
            for side in (-1, 1):
                scene.walls.append((side * rng.uniform(4, 9), rng.uniform(3, 20), tex("wall", fmin=0.3, fmax=8.0)))
        z = -5.0
        while z < z_end:
            x = rng.choice([-1, 1]) * rng.uniform(1.2, 9)
            r = rng.random()
            if r < 0.4:   # tree trunks
                scene.cylinders.append((np.array([x, z]), rng.uniform(0.15, 0.5), rng.uniform(3, 12),
                                        tex("tree", fmin=1.0, fmax=16.0)))
            elif r < 0.75:   # rocks half-buried in the ground
                rad = rng.uniform(0.3, 1.5)
                scene.spheres.append((np.array([x, rng.uniform(0, 0.6) * rad, z]), rad,
                                      tex("wall", fmin=0.8, fmax=14.0)))
            else:
                size = rng.uniform([0.4, 0.3, 0.4], [2.5, 2.5, 2.5])
                lo = np.array([x - size[0] / 2, -size[1], z])
                scene.boxes.append((lo, np.array([x + size[0] / 2, 0.0, z + size[2]]),
                                    tex("object", fmin=0.6, fmax=14.0)))
            z += rng.uniform(0.6, 2.5)
        for _ in range(rng.integers(2, 6)):   # distant hills / boulders give far depth structure
            rad = rng.uniform(8, 25)
            c = np.array([rng.uniform(-40, 40), rad * rng.uniform(0.2, 0.7), rng.uniform(40, z_end + 40)])
            scene.spheres.append((c, rad, tex("ground", fmin=0.1, fmax=4.0)))
    # Drawn last: the worlds' geometry and textures are the same as before the sky had clouds.
    scene.sky = Sky.random(rng)
    return scene
