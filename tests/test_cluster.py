"""``--cluster``: extraction and matching on a local Dask cluster of 2 workers give what
a single-machine run gives, also when a worker or the driver is killed mid-run; and on a
cluster started the way a real one starts (``dask scheduler``, ``dask worker`` processes)."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import distributed
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import h5_contents, make_texture, write_bad_images, write_image

from giftcli.cli import cli
from giftcli.cluster.driver import extract_on_cluster, match_on_cluster
from giftcli.cluster.engine import ClusterError, ClusterSpec, connect
from giftcli.cluster.shards import Shard, make_shards
from giftcli.cluster.workers import DescriptorPlugin
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import make_detector
from giftcli.features.extraction import provenance
from giftcli.io.features_file import H5FeatureSink, H5FeatureSource, read_features
from giftcli.io.h5_reading import list_h5_names, read_attrs
from giftcli.io.matches_file import H5MatchSink, read_matches
from giftcli.matching.match_pairs import match_provenance
from giftcli.matching.mutual_nn import MatchConfig
from giftcli.matching.pairs import pairs_exhaustive
from giftcli.model.weights import WeightsError, read_manifest

DATA = Path(__file__).parent / "data"
SETTINGS = [
    "--descriptor",
    "gift",
    "--max-keypoints",
    "60",
    "--resize-max",
    "240",
    "--precision",
    "fp32",
]
GIFT = [sys.executable, "-m", "giftcli"]


@pytest.fixture(scope="module", autouse=True)
def environment_kept():
    """Dask's nanny sets its workers' environment (``MALLOC_TRIM_THRESHOLD_``, ...) in the
    process that starts them, here pytest's: the tests after these get theirs back."""
    saved = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """The test images (tests/data) and 8 small textures."""
    root = tmp_path_factory.mktemp("collection") / "images"
    for i in range(8):
        write_image(root / f"tex/{i:02d}.png", make_texture(90, 120, seed=20 + i))
    shutil.copytree(DATA / "rot90", root / "rot90", ignore=shutil.ignore_patterns("H_*"))
    return root


@pytest.fixture(scope="module")
def cluster():
    """A local cluster of 2 worker processes, as ``--cluster tcp://...`` reaches one."""
    with (
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
            silence_logs=logging.ERROR,
        ) as local,
        distributed.Client(local) as client,
    ):
        yield local.scheduler_address, client


def gift(*args) -> None:
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output


def assert_same_features(path: Path, reference: Path) -> None:
    assert list_h5_names(path) == list_h5_names(reference)
    assert read_attrs(path) == read_attrs(reference)
    for name in list_h5_names(reference):
        got, want = read_features(path, name), read_features(reference, name)
        assert len(want.keypoints) > 0
        np.testing.assert_array_equal(got.keypoints, want.keypoints)
        np.testing.assert_array_equal(got.scores, want.scores)
        np.testing.assert_array_equal(got.image_size, want.image_size)
        np.testing.assert_allclose(got.descriptors, want.descriptors, atol=1e-5)


def table_rows(database: Path, table: str) -> list[tuple]:
    with contextlib.closing(sqlite3.connect(database)) as con:
        return con.execute(f"SELECT * FROM {table} ORDER BY 1").fetchall()


@pytest.fixture(scope="module")
def reference(collection, random_weights_dir, tmp_path_factory) -> Path:
    """Single-machine features of ``collection`` (gift, seeded random weights)."""
    out = tmp_path_factory.mktemp("reference") / "features.h5"
    gift("extract", collection, "-o", out, "--weights", random_weights_dir, *SETTINGS, "-q")
    return out


def extract_api(collection, out, weights_dir, spec, shard_size=2) -> object:
    descriptor = load_descriptor("gift", "cpu", weights_dir, "fp32")
    detector = make_detector("dog", max_keypoints=60, one_per_location=True)  # as extract's
    sink = H5FeatureSink(out, provenance(detector, descriptor, 240))
    return extract_on_cluster(
        spec, out, collection, sink, detector, descriptor, 240,
        weights=weights_dir, shard_size=shard_size,
    )  # fmt: skip


# --- same results as one machine --------------------------------------------------------


def test_local_cluster_extracts_and_matches_as_one_machine(
    collection, reference, random_weights_dir, tmp_path
):
    weights = ["--weights", random_weights_dir]
    one, two = tmp_path / "one", tmp_path / "two"
    gift("extract", collection, "--database", one / "db.db", *weights, *SETTINGS, "-q")
    gift("match", reference, "-o", one / "matches.h5", "--database", one / "db.db", "-q")
    gift(
        "extract", collection, "-o", two / "features.h5", "--database", two / "db.db",
        *weights, *SETTINGS, "-q", "--cluster", "local:2", "--shard-size", 3,
    )  # fmt: skip
    assert h5_contents(two / "features.h5") == h5_contents(reference)  # (1 thread in both)
    gift(
        "match", two / "features.h5", "-o", two / "matches.h5", "--database", two / "db.db",
        "-q", "--cluster", "local:2", "--shard-size", 7,
    )  # fmt: skip
    assert len(list_h5_names(one / "matches.h5")) == 45
    assert h5_contents(two / "matches.h5") == h5_contents(one / "matches.h5")
    for table in (
        "cameras",
        "images",
        "keypoints",
        "descriptors",
        "matches",
        "two_view_geometries",
    ):
        assert table_rows(two / "db.db", table) == table_rows(one / "db.db", table), table
    assert [len(r) for r in table_rows(one / "db.db", "images")] != []
    assert sorted(p.name for p in two.iterdir()) == ["db.db", "features.h5", "matches.h5"]


# --- faults -------------------------------------------------------------------------------


@contextlib.contextmanager
def a_worker_killed_mid_run(client, output: Path) -> Iterator[list[int]]:
    """Within the block (a run writing ``output``), a thread SIGKILLs a worker process
    with a task once a first shard is finished (its record written); yields the list
    that gets its pid."""
    shards = output.with_name(output.name + ".shards")
    pids = client.run(os.getpid)  # {worker address: pid}
    killed: list[int] = []
    stop = threading.Event()

    def kill() -> None:
        while not stop.is_set():
            finished = [p for p in shards.glob("*.json") if p.name != "plan.json"]
            busy = [a for a, keys in client.processing().items() if keys and a in pids]
            if finished and busy:
                killed.append(pids[busy[0]])
                os.kill(pids[busy[0]], signal.SIGKILL)
                return
            time.sleep(0.002)

    killer = threading.Thread(target=kill)
    killer.start()
    try:
        yield killed
    finally:
        stop.set()
        killer.join()


def assert_same_matches(path: Path, reference: Path, pairs: list) -> None:
    assert read_attrs(path) == read_attrs(reference)
    assert sorted(list_h5_names(path)) == sorted(list_h5_names(reference))
    for name0, name1 in pairs:
        got, want = read_matches(path, name0, name1), read_matches(reference, name0, name1)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_a_killed_worker_loses_only_its_task(
    cluster, collection, reference, random_weights_dir, tmp_path
):
    address, client = cluster
    out = tmp_path / "features.h5"
    with a_worker_killed_mid_run(client, out) as killed:
        report = extract_api(collection, out, random_weights_dir, ClusterSpec(address=address))
    assert len(killed) == 1 and killed[0] not in client.run(os.getpid).values()  # replaced
    assert report.failed == {}
    assert_same_features(out, reference)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5"]


def test_a_killed_worker_loses_only_its_matching_task(cluster, reference, tmp_path):
    address, client = cluster
    one, out = tmp_path / "one.h5", tmp_path / "matches.h5"
    gift("match", reference, "-o", one, "-q")
    source = H5FeatureSource(reference)
    pairs = pairs_exhaustive(source.names())
    sink = H5MatchSink(out, match_provenance(source.attrs, MatchConfig()))
    with a_worker_killed_mid_run(client, out) as killed:
        spec = ClusterSpec(address=address)
        report = match_on_cluster(spec, out, source, pairs, [sink], shard_size=3)
    assert len(killed) == 1 and killed[0] not in client.run(os.getpid).values()
    assert report.done == len(pairs) == 45
    assert_same_matches(out, one, pairs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["matches.h5", "one.h5"]


def test_a_killed_driver_resumes_from_the_finished_shards(
    cluster, collection, reference, random_weights_dir, tmp_path
):
    address, _ = cluster
    out = tmp_path / "features.h5"
    shards = out.with_name("features.h5.shards")
    args = [*GIFT, "extract", collection, "-o", out, "--weights", random_weights_dir, *SETTINGS]
    args = [str(a) for a in (*args, "--shard-size", 2, "--cluster", address)]
    records = lambda: {p.stem for p in shards.glob("*.json")} - {"plan"}  # noqa: E731
    driver = subprocess.Popen([*args, "-q"], stderr=subprocess.PIPE)
    try:  # stopped once it merged a shard, killed once the workers finished two more
        deadline = time.monotonic() + 120
        while not list(out.with_name("features.h5.staging").glob("*.h5")):
            assert driver.poll() is None and time.monotonic() < deadline
            time.sleep(0.005)
        driver.send_signal(signal.SIGSTOP)
        while len(records()) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        driver.send_signal(signal.SIGKILL)
    finally:
        driver.kill()
        driver.wait()
    assert driver.returncode == -signal.SIGKILL
    finished = records()
    rerun = subprocess.run(args, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    found = re.search(r"(\d+) finished shard\(s\) of an earlier run found", rerun.stderr)
    assert found and int(found.group(1)) >= len(finished) >= 2  # (the dead driver's tasks go on)
    assert_same_features(out, reference)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5"]


def test_bad_images_are_reported_by_name_and_the_rest_is_done(
    cluster, collection, random_weights_dir, tmp_path
):
    address, _ = cluster
    root = tmp_path / "images"
    shutil.copytree(collection / "tex", root)
    expected = write_bad_images(root)
    out = tmp_path / "features.h5"
    result = CliRunner().invoke(
        cli,
        [
            "extract", str(root), "-o", str(out), "--weights", str(random_weights_dir),
            *SETTINGS, "-q", "--cluster", address,
        ],
    )  # fmt: skip
    assert result.exit_code == 1
    assert f"{len(expected)} image(s) failed: " + ", ".join(sorted(expected)) in result.output
    for name, message in expected.items():
        assert f"{root / name}: " in result.output and message in result.output
    assert list_h5_names(out) == [f"{i:02d}.png" for i in range(8)]


def test_an_image_that_fails_its_task_every_time_is_reported_alone(
    collection, reference, random_weights_dir, tmp_path, monkeypatch
):
    import giftcli.features.extraction as extraction

    describe = extraction.describe_image

    def poisoned(image, *args):
        if image.shape[:2] == (320, 240):  # rot90/2.png: an uncaught failure in a library
            raise RuntimeError("poisoned")
        return describe(image, *args)

    monkeypatch.setattr(extraction, "describe_image", poisoned)
    with distributed.LocalCluster(  # workers in this process see the patch
        n_workers=2,
        processes=False,
        protocol="tcp",
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
    ) as local:
        spec = ClusterSpec(address=local.scheduler_address)
        report = extract_api(collection, tmp_path / "features.h5", random_weights_dir, spec, 4)
    assert list(report.failed) == ["rot90/2.png"]
    assert "failed on every try (RuntimeError: poisoned)" in report.failed["rot90/2.png"]
    names = [n for n in list_h5_names(reference) if n != "rot90/2.png"]
    assert list_h5_names(tmp_path / "features.h5") == names
    for name in names:
        np.testing.assert_array_equal(
            read_features(tmp_path / "features.h5", name).keypoints,
            read_features(reference, name).keypoints,
        )


# --- weights, plan, options -------------------------------------------------------------


def test_workers_check_the_weights_they_are_sent(random_weights_dir):
    descriptor = load_descriptor("gift", "cpu", random_weights_dir, "fp32")
    plugin = DescriptorPlugin.of(descriptor, "cpu", random_weights_dir)
    entry, data = plugin.files["gift"]
    assert data == (random_weights_dir / "gift.pt").read_bytes()
    assert entry == read_manifest(random_weights_dir)["gift"]
    assert plugin.descriptor().sha256 == descriptor.sha256
    corrupt = bytearray(data)
    corrupt[-1] ^= 1
    files = {"gift": (entry, bytes(corrupt))}
    bad = DescriptorPlugin("gift", "cpu", "fp32", descriptor.sha256, files)
    with pytest.raises(WeightsError, match="does not match the manifest"):
        bad.descriptor()
    other = DescriptorPlugin("gift", "cpu", "fp32", "0" * 64, plugin.files)
    with pytest.raises(WeightsError, match="not the driver's"):
        other.descriptor()


@pytest.mark.parametrize(
    ("name", "sent"),
    [("gift-s", ["gift-dw"]), ("gift-xf-s", ["gift-xf-s", "xfeat"]), ("xfeat", ["xfeat"])],
)
def test_workers_get_every_file_a_descriptor_loads(random_weights_dir, name, sent):
    """A reading (``gift-s``) is sent its model's file, ``gift-xf`` XFeat's as well."""
    descriptor = load_descriptor(name, "cpu", random_weights_dir, "fp32")
    plugin = DescriptorPlugin.of(descriptor, "cpu", random_weights_dir)
    assert sorted(plugin.files) == sent
    on_worker = plugin.descriptor()
    assert on_worker.name == name and on_worker.sha256 == descriptor.sha256
    image, xy = make_texture(64, 96), np.array([[30.0, 40.0], [70.0, 20.0]])
    np.testing.assert_array_equal(on_worker.describe(image, xy), descriptor.describe(image, xy))


def test_shards_keep_their_names_when_some_items_are_done():
    names = [f"{i}.png" for i in range(7)]
    shards = make_shards(names, 3)
    assert [len(s.items) for s in shards] == [3, 3, 1]
    assert [n for s in shards for n in s.items] == names
    resumed = make_shards(names, 3, done={"0.png", "1.png", "2.png", "4.png"})
    assert [s.items for s in resumed] == [("3.png", "5.png"), ("6.png",)]
    assert [s.id for s in resumed] == [s.id for s in shards[1:]]
    assert [s.id for s in shards[0].split()] == [Shard.of([n]).id for n in names[:3]]


@pytest.mark.parametrize(
    "value", ["local:0", "local", "tcp://host", "http://host:8786", "host:8786"]
)
def test_a_cluster_that_is_not_local_n_or_an_address_is_a_usage_error(value, tmp_path):
    result = CliRunner().invoke(cli, ["extract", str(tmp_path), "-o", "f.h5", "--cluster", value])
    assert result.exit_code == 2
    assert "expected local:N" in result.output
    assert ClusterSpec.parse("local:3") == ClusterSpec(workers=3)
    assert str(ClusterSpec.parse("tcp://10.0.0.1:8786")) == "tcp://10.0.0.1:8786"


def test_cluster_errors_are_one_line(monkeypatch, scene_matches, tmp_path):
    result = CliRunner().invoke(cli, ["match", "--database", "x.db", "--cluster", "local:2"])
    assert result.exit_code == 2 and "give FEATURES" in result.output
    monkeypatch.setitem(sys.modules, "distributed", None)  # not installed
    with (
        pytest.raises(ClusterError, match=r"pip install 'gift\[cluster\]'"),
        connect(ClusterSpec(workers=2)),
    ):
        pass
    features, _ = scene_matches
    result = CliRunner().invoke(
        cli, ["match", str(features), "-o", str(tmp_path / "m.h5"), "--cluster", "local:2"]
    )
    assert result.exit_code == 1
    assert "Error: --cluster local:2: needs Dask" in result.output


# --- a cluster of separate processes, started with Dask's command line ----------------

DASK = Path(sys.executable).with_name("dask")
START_TIMEOUT_S = 600
"""A limit for a worker process to join (seconds): their start-up, torch imported, is
slow on a busy machine."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ProcessCluster:
    """A ``dask scheduler`` process and ``dask worker`` processes (one thread, no nanny:
    a killed worker stays dead, as a lost machine does) on 127.0.0.1."""

    def __init__(self, log: Path) -> None:
        self.address = f"tcp://127.0.0.1:{free_port()}"
        self.env = {
            **os.environ,
            "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
        }  # this checkout's giftcli
        self.log = log.open("w")
        self.processes: list[subprocess.Popen] = []
        port = self.address.rsplit(":", 1)[1]
        self._start("scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard")
        self.client = distributed.Client(self.address, timeout=f"{START_TIMEOUT_S}s")

    def _start(self, *args: str) -> None:
        self.processes.append(
            subprocess.Popen(
                [str(DASK), *args], env=self.env, stdout=self.log, stderr=subprocess.STDOUT
            )
        )

    def start_worker(self) -> None:
        count = len(self.client.scheduler_info()["workers"])
        self._start(
            "worker", self.address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
        )  # fmt: skip
        self.client.wait_for_workers(count + 1, timeout=START_TIMEOUT_S)

    def close(self) -> None:
        self.client.close()
        for process in reversed(self.processes):
            process.terminate()
        for process in self.processes:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self.log.close()


@pytest.fixture(scope="module")
def processes(tmp_path_factory):
    saved = dict(os.environ)
    cluster = ProcessCluster(tmp_path_factory.mktemp("dask") / "dask.log")
    try:
        cluster.start_worker()
        cluster.start_worker()
        yield cluster
    finally:
        cluster.close()
        os.environ.clear()
        os.environ.update(saved)


def run_gift_killing_a_worker(cluster: ProcessCluster, args: list, output: Path) -> None:
    """Run ``gift ARGS --cluster ADDRESS`` as a process while a worker process is killed;
    the killed one is replaced afterwards (a new machine joining)."""
    command = [*GIFT, *map(str, args), "-q", "--cluster", cluster.address]
    with a_worker_killed_mid_run(cluster.client, output) as killed:
        result = subprocess.run(command, env=cluster.env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert len(killed) == 1
    assert killed[0] not in cluster.client.run(os.getpid).values()  # it is gone
    assert len(cluster.client.scheduler_info()["workers"]) == 1
    cluster.start_worker()


def test_extract_and_match_on_dask_processes_with_a_worker_killed(
    processes, collection, reference, random_weights_dir, tmp_path
):
    features, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    extract = ["extract", collection, "-o", features, "--weights", random_weights_dir]
    run_gift_killing_a_worker(processes, [*extract, *SETTINGS, "--shard-size", 2], features)
    assert h5_contents(features) == h5_contents(reference)
    one = tmp_path / "one.h5"
    subprocess.run([*GIFT, "match", str(reference), "-o", str(one), "-q"], check=True)
    run_gift_killing_a_worker(
        processes, ["match", features, "-o", matches, "--shard-size", 3], matches
    )
    assert h5_contents(matches) == h5_contents(one)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "matches.h5", "one.h5"]
