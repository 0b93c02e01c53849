"""COLMAP databases: schemas, cameras, feature and match import, geometric verification."""
