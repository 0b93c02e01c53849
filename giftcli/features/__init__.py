"""Keypoints and descriptors: detectors, descriptors, named settings, folder extraction."""
