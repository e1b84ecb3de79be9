"""Build the SlowTV dataset: download, extract and decimate frames, estimate intrinsics, split."""
