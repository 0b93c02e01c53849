"""Finished shards into the outputs, through the sinks of a single-machine run.

Items go in the order given (the plan's), so the outputs get what a single-machine run
writes, in its order (which fixes a COLMAP database's image ids). Each item is read
once and put once: the merge costs time linear in the output's size (the sinks' own
commits are linear too: see :mod:`giftcli.io.staged_h5`).
"""

from __future__ import annotations

from pathlib import Path

from ..io.hdf5 import names_to_pair, read_features
from ..io.staged_h5 import open_h5
from ..types import FeatureSink, MatchSink, Pair


def merge_features(shard_file: Path, names: list[str], sink: FeatureSink) -> list[str]:
    """Put the features of ``names`` from a shard's features file into ``sink``; returns
    the names without keypoints."""
    empty = []
    for name in names:
        features = read_features(shard_file, name)
        if len(features.keypoints) == 0:
            empty.append(name)
        sink.put(name, features)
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
