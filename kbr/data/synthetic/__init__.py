from kbr.data.synthetic.generate import SyntheticConfig, ensure_synthetic_dataset, generate

__all__ = ["SyntheticConfig", "ensure_synthetic_dataset", "generate"]
