"""gift: GIFT local features (group-invariant descriptors) for matching and SfM."""

__version__ = "0.1.0"
