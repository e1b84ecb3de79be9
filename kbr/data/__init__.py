from kbr.data.base import FrameError, SlowTVDataset, VideoDataset, read_image, read_intrinsics

__all__ = ["FrameError", "SlowTVDataset", "VideoDataset", "read_image", "read_intrinsics"]
