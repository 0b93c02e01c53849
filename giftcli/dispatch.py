"""Where ``gift extract`` and ``gift match`` run: in this process or on a Dask cluster.

The one place that chooses. :func:`extract` and :func:`match` are
:func:`giftcli.features.extraction.extract` and :func:`giftcli.matching.match_pairs.match`
(which check the input and open the outputs) with a ``cluster`` to run on: given one, the
work inside the opened outputs is :mod:`giftcli.cluster.driver`'s instead of this
process's loop. The layers below know nothing of the cluster; the cluster's tasks call
them.
"""

from __future__ import annotations

import functools
from pathlib import Path

from .cluster.driver import extract_on_cluster, match_on_cluster
from .cluster.engine import ClusterSpec
from .features import extraction
from .features.presets import DEFAULT_PRESET, ExtractSettings
from .matching import match_pairs
from .types import Pair


def extract(
    image_dir: Path,
    output: Path | None = None,
    settings: ExtractSettings | str = DEFAULT_PRESET,
    *,
    cluster: ClusterSpec | str | None = None,
    shard_size: int | None = None,
    **options,
) -> extraction.ExtractReport:
    """:func:`giftcli.features.extraction.extract` (``options`` are its keyword
    arguments), on the Dask cluster ``cluster`` (``local:N``, ``tcp://HOST:PORT``) when
    given, ``shard_size`` images a task (:func:`giftcli.cluster.driver.extract_on_cluster`).

    Raises:
        ValueError: ``shard_size`` without ``cluster``; see also the function above.
    """
    run = extraction.extract_features
    if cluster is not None:
        run = functools.partial(
            extract_on_cluster,
            cluster,
            output or options.get("colmap_db"),
            weights=options.get("weights"),
            overwrite=options.get("overwrite", False),
            shard_size=shard_size,
        )
    elif shard_size is not None:
        raise ValueError("shard_size needs a cluster")
    return extraction.extract(image_dir, output, settings, run=run, **options)


def match(
    features: Path | None,
    output: Path | None = None,
    *,
    pairs: Path | list[Pair] | None = None,
    cluster: ClusterSpec | str | None = None,
    shard_size: int | None = None,
    **options,
) -> match_pairs.MatchReport:
    """:func:`giftcli.matching.match_pairs.match` (``options`` are its keyword
    arguments), on the Dask cluster ``cluster`` when given, ``shard_size`` pairs a task
    (:func:`giftcli.cluster.driver.match_on_cluster`); a cluster matches a features file.

    Raises:
        ValueError: a cluster without ``features``, ``shard_size`` without ``cluster``;
            see also the function above.
    """
    run = match_pairs.match_pairs
    if cluster is not None:
        if features is None:
            raise ValueError("a cluster matches a features file: give features (gift extract -o)")
        run = functools.partial(
            match_on_cluster,
            cluster,
            output or options.get("colmap_db"),
            overwrite=options.get("overwrite", False),
            shard_size=shard_size,
        )
    elif shard_size is not None:
        raise ValueError("shard_size needs a cluster")
    return match_pairs.match(features, output, pairs=pairs, run=run, **options)
