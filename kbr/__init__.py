"""kbr: Kick Back & Relax (self-supervised monocular depth from SlowTV) as an experiment platform."""

__version__ = "0.1.0"
