"""Finished shards into the outputs, through the sinks of a single-machine run.

Items go in the order given (the plan's), so the outputs get what a single-machine run
writes, in its order (which fixes a COLMAP database's image ids). Each item is read
once and put once: the merge costs time linear in the output's size (the sinks' own
commits are linear too: see :mod:`giftcli.h5io`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..detectors import Keypoints
from ..extraction import FeatureSink, ImageFeatures
from ..h5io import names_to_pair, open_h5, read_features
from ..match_features import MatchSink
from ..pairs import Pair


def merge_features(shard_file: Path, names: list[str], sink: FeatureSink) -> list[str]:
    """Put the features of ``names`` from a shard's features file into ``sink``; returns
    the names without keypoints."""
    empty = []
    for name in names:
        stored = read_features(shard_file, name)
        count = len(stored.keypoints)
        if count == 0:
            empty.append(name)
        keypoints = Keypoints(
            stored.keypoints,
            stored.scores,
            np.zeros(count, np.float32),  # sizes, angles, octaves: not stored, not written
            np.full(count, -1, np.float32),
            np.zeros(count, np.int32),
        )
        w, h = stored.image_size.tolist()
        sink.put(name, ImageFeatures(keypoints, stored.descriptors, (w, h)))
    return empty


def merge_matches(shard_file: Path, pairs: list[Pair], sinks: list[MatchSink]) -> list[int]:
    """Put the matches of ``pairs`` from a shard's matches file into every sink that
    lacks them; returns the number of matches of each pair."""
    counts = []
    with open_h5(shard_file) as f:
        for name0, name1 in pairs:
            entry = f[names_to_pair(name0, name1)]
            matches0, scores0 = entry["matches0"][()], entry["matching_scores0"][()]
            for sink in sinks:
                if not sink.is_done(name0, name1):
                    sink.put(name0, name1, matches0, scores0)
            counts.append(int((matches0 >= 0).sum()))
    return counts
