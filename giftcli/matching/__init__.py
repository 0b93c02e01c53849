"""Matching features: image pairs files, mutual nearest neighbours, a collection's pairs."""
