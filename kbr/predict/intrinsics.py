"""Camera intrinsics for point clouds: ``--K`` as typed, or the EXIF focal length of an image."""
from __future__ import annotations

import math

import numpy as np
from PIL.ExifTags import IFD, Base

_FP_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}   # FocalPlaneResolutionUnit: inch, cm, (mm, um)


def _exif_value(exif, tag: Base) -> float | None:
    """A positive numeric EXIF tag from IFD0 or the Exif sub-IFD (where cameras put focal tags)."""
    if exif is None:
        return None
    for ifd in (exif, exif.get_ifd(IFD.Exif) if hasattr(exif, "get_ifd") else {}):
        v = ifd.get(tag) if ifd else None
        if v is None:
            continue
        try:
            v = float(v[0] / v[1]) if isinstance(v, tuple) and len(v) == 2 else float(v)
        except (TypeError, ValueError, ZeroDivisionError):
            continue
        if math.isfinite(v) and v > 0:
            return v
    return None


def exif_intrinsics(exif, h: int, w: int) -> np.ndarray | None:
    """fx, fy, cx, cy (pixels of the (h, w) image) from EXIF, principal point at the centre.

    FocalLengthIn35mmFilm f35: fx = fy = f35 / 36 * (long side), 36 mm being the long side of a
    35 mm frame (for landscape images the usual f35 / 36 * W). Otherwise FocalLength (mm) with
    FocalPlaneX/YResolution (pixels per unit of the sensor image, rescaled by width / ExifImageWidth
    when the file was resized). None when neither is present.
    """
    f35 = _exif_value(exif, Base.FocalLengthIn35mmFilm)
    if f35 is not None:
        f = f35 / 36.0 * max(h, w)
        return np.array([f, f, w / 2, h / 2])
    f_mm, xres = _exif_value(exif, Base.FocalLength), _exif_value(exif, Base.FocalPlaneXResolution)
    if f_mm is None or xres is None:
        return None
    unit = _FP_UNIT_MM.get(int(_exif_value(exif, Base.FocalPlaneResolutionUnit) or 2))
    if unit is None:
        return None
    yres = _exif_value(exif, Base.FocalPlaneYResolution) or xres
    sx = w / (_exif_value(exif, Base.ExifImageWidth) or w)
    sy = h / (_exif_value(exif, Base.ExifImageHeight) or h)
    return np.array([f_mm * xres / unit * sx, f_mm * yres / unit * sy, w / 2, h / 2])


def parse_K(text: str) -> np.ndarray:
    """'fx,fy,cx,cy' (pixels of the original image) -> array of 4 floats; ValueError otherwise."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise ValueError(f"--K '{text}': expected fx,fy,cx,cy in pixels of the original image, fx and fy > 0")
    return np.array(vals)
