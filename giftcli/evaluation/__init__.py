"""Measuring descriptors and matches: PCK on homography pairs, sweeps, relative-pose errors."""
