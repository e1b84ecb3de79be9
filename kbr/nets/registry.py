"""Encoder construction through timm with clear errors for unknown names and offline weights."""
from __future__ import annotations

import timm
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# kbr's own encoders, by name, beside timm's.
KBR_ENCODERS = ("flow_pyramid",)


def list_encoders(pattern: str = "*") -> list[str]:
    from fnmatch import fnmatch

    return [n for n in KBR_ENCODERS if fnmatch(n, pattern)] + timm.list_models(pattern)


def create_encoder(name: str, pretrained: bool | str = False, in_chans: int = 3, **kwargs) -> nn.Module:
    """A timm ``features_only`` encoder. Unknown names and failed weight downloads raise clearly.
    ``pretrained`` true: timm's hub weights; a string: a local file or ``pip:<module>`` (``kbr.nets.weights``).

    ``name`` may carry a pretrained tag (``convnext_base.fb_in1k``): pin it, since an untagged name
    resolves to whatever timm currently ranks first (for ConvNeXt in timm >= 1.0, ImageNet-22k
    fine-tuned weights rather than the ImageNet-1k ones the official KBR models started from).
    """
    arch = name.split(".", 1)[0]
    if arch == "flow_pyramid":
        from kbr.nets.flow import FlowPyramidEncoder

        if pretrained:
            raise ValueError("encoder 'flow_pyramid' has no weights to load: set pretrained=false")
        return FlowPyramidEncoder(in_chans=in_chans, **kwargs)
    if arch not in timm.list_models():
        close = timm.list_models(f"*{arch.split('_')[0]}*")[:10]
        raise ValueError(f"Unknown backbone '{name}' (model.*.encoder). timm has no such model; "
                         f"similar names: {close or 'none'}. See timm.list_models().")
    if isinstance(pretrained, str):   # a local weights file (kbr.nets.weights), never the hub
        from kbr.nets.weights import load_into_features, load_local_weights

        if in_chans != 3:
            raise ValueError(f"pretrained='{pretrained}' for '{name}': local weights are for 3-channel inputs, "
                             f"this encoder takes {in_chans}")
        full = load_local_weights(name, pretrained)
        encoder = timm.create_model(name, pretrained=False, features_only=True, in_chans=in_chans, **kwargs)
        load_into_features(encoder, full, f"pretrained weights '{pretrained}' for '{name}'")
        return encoder
    try:
        return timm.create_model(name, pretrained=pretrained, features_only=True, in_chans=in_chans, **kwargs)
    except Exception as e:  # noqa: BLE001 - re-raised with context
        if pretrained:
            raise RuntimeError(
                f"Could not load pretrained weights for '{name}' ({type(e).__name__}: {e}). "
                "Pretrained weights come from the timm/Hugging Face hub: check network access or a "
                "pre-populated HF cache (HF_HOME), or set pretrained=false.") from e
        raise
