"""Whether features, pairs and matches fit together: checked before anything is matched
or imported, so that bad input never leaves a half-written output."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from ..runtime.errors import listing
from ..types import FeatureSource, Pair
from .matches_file import MatchInputError, check_pair_keys

FEATURE_PROVENANCE_KEYS = (
    "descriptor",
    "descriptor_dim",
    "weights_sha256",
    "detector",
    "detector_config",
    "resize_max",
)
"""Features-file attributes copied into a matches file: they say what was matched."""


def validate_match_input(
    source: FeatureSource,
    pairs: list[Pair],
    pairs_where: str,
    expected_descriptor: str | None = None,
) -> dict[str, tuple[int, int]]:
    """Check that ``pairs`` can be matched from ``source``; returns its :meth:`shapes`
    (images with unusable datasets are in ``source.bad``, for the caller to leave out).

    Raises:
        MatchInputError: pairs naming images the source lacks (all listed), features of
            another descriptor than ``expected_descriptor``, or images whose descriptor
            dimension differs from the file's.
    """
    descriptor = source.attrs.get("descriptor")
    if expected_descriptor is not None and descriptor != expected_descriptor:
        raise MatchInputError(
            f"{source.path}: holds {descriptor!r} descriptors, expected {expected_descriptor!r}"
        )
    shapes = source.shapes()
    missing = sorted({n for pair in pairs for n in pair if n not in shapes and n not in source.bad})
    if missing:
        raise MatchInputError(
            f"{pairs_where}: {len(missing)} image(s) not in {source.path}: {listing(missing)}"
        )
    used = sorted({n for pair in pairs for n in pair if n in shapes})
    dims = {n: shapes[n][1] for n in used if shapes[n][0] > 0}
    expected_dim = source.attrs.get("descriptor_dim")
    if expected_dim is None and dims:
        expected_dim = Counter(dims.values()).most_common(1)[0][0]
    odd = [f"{n} ({d})" for n, d in dims.items() if d != expected_dim]
    if odd:
        raise MatchInputError(
            f"{source.path}: descriptor dimension {expected_dim} expected, "
            f"but these images differ: {listing(odd)}"
        )
    check_pair_keys(used, source.path)
    return shapes


def check_same_features(matches_attrs: dict, features_attrs: dict, matches: Path) -> None:
    """Refuse a matches file made from other features than ``features_attrs`` describe.

    Raises:
        MatchInputError: a provenance key differs.
    """
    for key in FEATURE_PROVENANCE_KEYS:
        if (
            key in matches_attrs
            and key in features_attrs
            and matches_attrs[key] != features_attrs[key]
        ):
            raise MatchInputError(
                f"{matches}: made from features with {key}={matches_attrs[key]!r}, "
                f"but the features file has {features_attrs[key]!r}"
            )
