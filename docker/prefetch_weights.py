"""Download the pretrained encoders of a model config into the weights cache (HF_HOME / TORCH_HOME).

Run it once where there is internet (a login node), with the same cache folder the jobs mount at
/cache, so that compute nodes without internet find the weights:

    apptainer run --bind ~/.cache/kbr:/cache kbr.sif python /opt/kbr/docker/prefetch_weights.py
    python docker/prefetch_weights.py --model kbr --dry-run     # only list the encoders

The encoder names are read from conf/model/<model>.yaml (every entry with `pretrained: true`) and
loaded through kbr's own encoder factory, so the cached files are exactly the ones training asks
for (timm resolves a bare name such as `convnext_base` to its default pretrained tag).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import yaml

from kbr.config import CONFIG_DIR as CONF_DIR   # the configs the installed package composes


def pretrained_encoders(model_yaml: Path) -> list[str]:
    """Encoder names of the networks that load pretrained weights, in file order, without repeats."""
    found: list[str] = []

    def walk(node):
        if isinstance(node, dict):
            if node.get("pretrained") is True and isinstance(node.get("encoder"), str):
                if node["encoder"] not in found:
                    found.append(node["encoder"])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(yaml.safe_load(model_yaml.read_text()))
    return found


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="kbr", help="conf/model/<MODEL>.yaml (default: kbr, the paper's)")
    ap.add_argument("--conf-dir", type=Path, default=CONF_DIR)
    ap.add_argument("--dry-run", action="store_true", help="list the encoders, download nothing")
    args = ap.parse_args(argv)

    names = pretrained_encoders(args.conf_dir / "model" / f"{args.model}.yaml")
    if not names:
        print(f"model={args.model}: no pretrained encoders, nothing to download")
        return 0
    if args.dry_run:
        print("\n".join(names))
        return 0

    import timm

    from kbr.nets.registry import create_encoder

    print(f"cache: HF_HOME={os.environ.get('HF_HOME', '(default)')} TORCH_HOME={os.environ.get('TORCH_HOME', '(default)')}")
    for name in names:
        cfg = timm.models.get_pretrained_cfg(name)
        tag = getattr(cfg, "hf_hub_id", None) or getattr(cfg, "url", None) or "?"
        try:
            create_encoder(name, pretrained=True)
        except RuntimeError as e:   # create_encoder's message says what to check
            print(f"{name}: FAILED: {e}")
            return 1
        print(f"{name}: cached ({tag})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
