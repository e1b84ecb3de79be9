"""The embedded dataset's camera motion, from the renderer's truth (kbr.data.synthetic.motion): the flow
splits into rotation and translation exactly, and the default render has translation a pose network can
see (pinned: a render change that shrinks the parallax fails here, not in a 5-minute demo)."""
import numpy as np
import pytest

from kbr.data.synthetic.generate import SyntheticConfig
from kbr.data.synthetic.motion import flow_split, sequence_motion

K = np.array([[100.0, 0, 80, 0], [0, 100.0, 48, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def pose(R=np.eye(3), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_pure_translation_and_pure_rotation_closed_form():
    depth = np.full((96, 160), 10.0)
    depth[:20] = 0                                        # sky rows: no parallax at infinity
    rot, trans = flow_split(depth, K, pose(t=(0.5, 0, 0)))   # sideways: f * tx / Z = 5 px everywhere
    assert np.allclose(rot, 0, atol=1e-9)
    assert np.allclose(trans[20:], 5.0, atol=1e-6) and np.all(trans[:20] == 0)
    a = np.deg2rad(1.0)                                   # yaw: about f * tan(a) at the principal point
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rot, trans = flow_split(depth, K, pose(R))
    assert rot[48, 80] == pytest.approx(100 * np.tan(a), rel=1e-6)
    assert rot[48, 0] > rot[48, 80]                      # the quadratic term grows toward the edges
    assert np.allclose(trans, 0, atol=1e-9)
    rot, trans = flow_split(depth, K, pose(t=(0, 0, -1.0)))  # forward 1 m at 10 m: zoom about (80, 48)
    assert trans[48, 80] == pytest.approx(0, abs=1e-9)
    assert trans[48, 150] == pytest.approx(70 / 9, rel=1e-6)  # (u - cx) * tz / (Z - tz)


@pytest.mark.parametrize("index,kind", [(0, "natural"), (4, "natural"), (1, "driving")])
def test_default_render_has_visible_translation(index, kind):
    cfg = SyntheticConfig()
    offsets = (1, 3, 5) if kind == "natural" else (1,)
    m = sequence_motion(cfg.seed, index, kind, offsets, shape=(96, 160) if index != 0 else (160, 96),
                        n_frames=cfg.frames_per_seq, keep=cfg.keep, every=cfg.every, version=cfg.version)
    o = m["offsets"]
    assert o[1]["translation_px"] > 0.5 and o[1]["rotation_px"] > 0.3, o
    if kind == "natural":
        # The parallax grows with the support offset: hand-held supports up to 5 frames away see more of it.
        assert o[1]["translation_px"] < o[3]["translation_px"] < o[5]["translation_px"], o
        assert o[5]["translation_over_1px"] > 0.6, o
    else:
        assert o[1]["translation_over_1px"] > 0.6, o
