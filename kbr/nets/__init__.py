"""Networks: plain nn.Modules, registered by name."""
from kbr.nets.depth import DepthNet, DispDecoder
from kbr.nets.pose import PoseNet
from kbr.nets.registry import create_encoder, list_encoders

__all__ = ["DepthNet", "DispDecoder", "PoseNet", "create_encoder", "list_encoders"]
