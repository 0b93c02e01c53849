"""Geometry from matches: two-view relative pose and COLMAP incremental reconstruction."""
