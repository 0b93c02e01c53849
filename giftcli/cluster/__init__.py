"""Extraction and matching of large collections on a Dask cluster (``--cluster``).

The driver (the ``gift`` process) cuts the work into shards of images or of pairs
(:mod:`.shards`), runs one Dask task per shard (:mod:`.tasks`, with the descriptor sent
to each worker once by :mod:`.workers`) and merges the finished shards, in plan order,
into the outputs the user asked for, through the same sinks a single-machine run
writes with, a whole shard at a time. :mod:`.engine` connects to the cluster and schedules
the shards; :mod:`.driver` puts it together for ``gift extract`` and ``gift match``.

Each task writes its shard with :class:`giftcli.io.staged_h5.StagedH5Writer` (crash-safe, and
resumable inside the shard) into ``<output>.shards/``, which the driver and every worker
must see at the same path (a shared filesystem on a real cluster). Dask is an optional
dependency (``pip install 'gift[cluster]'``); nothing here imports it before
:func:`.engine.connect`.
"""
