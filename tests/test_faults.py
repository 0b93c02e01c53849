"""Faults and bad input, command by command. Each case checks the exit status, the one
``Error: <path>: <problem>`` line and what the data looks like afterwards. Kills,
Ctrl-C and two writers at once run as real processes."""

from __future__ import annotations

import errno
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch
from click.testing import CliRunner
from conftest import make_texture, write_image

from giftcli.cli import cli
from giftcli.features.descriptors import SIFTDescriptor, load_descriptor
from giftcli.features.detectors import make_detector
from giftcli.features.extraction import describe_cost, extract_features, provenance
from giftcli.features.memory_guard import GB, DescribeCost, MemoryBudgetError, available_bytes
from giftcli.io import staged_h5
from giftcli.io.colmap import sinks as colmap_sinks
from giftcli.io.features_file import H5FeatureSink, read_features
from giftcli.io.h5_reading import list_h5_names, read_attrs
from giftcli.io.images import ImageError, list_images, read_image, resized_size
from giftcli.matching import match_pairs as match_features
from giftcli.runtime.interrupts import sticky_interrupts
from giftcli.runtime.output_lock import OutputBusyError, OutputLock
from giftcli.runtime.progress import progress_bar

GIFT = [sys.executable, "-m", "giftcli"]
SIFT = ["--descriptor", "sift", "--max-keypoints", "40", "-q"]
# gift, seeded random weights: slow enough to catch
LEARNED = ["--descriptor", "gift", "--max-keypoints", "40", "-q"]
INTERRUPTED = (
    "Error: interrupted; what was finished is kept (see above), "
    "and rerunning the same command resumes from there"
)


def gift(*args, env: dict | None = None):
    return CliRunner(env=env).invoke(cli, [str(a) for a in args], prog_name="gift")


def error_line(result, code: int = 1) -> str:
    """The one ``Error:`` line of a failed run (no traceback)."""
    assert result.exit_code == code, result.output + repr(result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    errors = [ln for ln in result.stderr.splitlines() if ln.startswith("Error: ")]
    assert len(errors) == 1, result.stderr
    return errors[0]


def images(root: Path, count: int = 3, size: tuple[int, int] = (64, 96)) -> Path:
    for i in range(count):
        write_image(root / f"{i:02d}.png", make_texture(*size, seed=i))
    return root


def litter(out: Path) -> list[str]:
    """What a run may leave beside ``out``: staging folder, lock, temporaries."""
    return sorted(p.name for p in out.parent.glob(out.name + ".*"))


def staged(out: Path) -> set[str]:
    return {p.name for p in out.with_name(out.name + ".staging").glob("*.npz")}


def wait_for(condition, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if condition():
            return
        time.sleep(0.001)
    raise AssertionError("the run ended or stalled before the condition held")


def terminal_run(args: list[str], **kwargs) -> subprocess.Popen:
    """``args`` as their own process with SIGINT as a terminal's command has it: a test
    run started in the background of a script inherits it ignored, and so would the run."""
    return subprocess.Popen(
        args,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        **kwargs,
    )


def interrupt_when(condition, proc: subprocess.Popen) -> str:
    """Ctrl-C ``proc`` once ``condition`` holds; checks that it exits with 130 saying it
    was interrupted, and returns its stderr."""
    wait_for(condition, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == INTERRUPTED
    return err


def kill_when(condition, proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` once ``condition`` holds (and in any case before returning)."""
    try:
        wait_for(condition, proc)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL


def lock_owner(out: Path) -> int | None:
    try:
        return int(out.with_name(out.name + ".lock").read_text())
    except (FileNotFoundError, ValueError):  # no lock yet, or its pid not yet written
        return None


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def sift_features(path: Path, image_dir: Path, max_keypoints: int = 40) -> Path:
    detector, descriptor = (
        make_detector("dog", max_keypoints=max_keypoints),
        load_descriptor("sift"),
    )
    sink = H5FeatureSink(path, provenance(detector, descriptor, 640))
    extract_features(image_dir, sink, detector, descriptor, 640)
    return path


# --- two writers ------------------------------------------------------------------------


def test_a_second_writer_fails_at_once_and_cannot_touch_the_first(weights_env, tmp_path):
    root = images(tmp_path / "images", 24)
    out = tmp_path / "feats.h5"
    (tmp_path / "first.txt").write_text("00.png\n01.png\n")
    args = [*GIFT, "extract", root, "-o", out, *LEARNED]
    args = [str(a) for a in args]
    subprocess.run(
        [*args, "--image-list", str(tmp_path / "first.txt")], env=weights_env, check=True
    )
    before = out.read_bytes()
    first = subprocess.Popen(args, env=weights_env, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: len(staged(out)) >= 2, first)
        first.send_signal(signal.SIGSTOP)  # holds its lock, mid-run
        work = staged(out)
        second = subprocess.run(
            [*args, "--overwrite"], env=weights_env, capture_output=True, text=True, timeout=300
        )
        assert second.returncode == 1
        assert second.stderr.splitlines()[-1] == (
            f"Error: {out}: another gift process (pid {first.pid}) is writing it; "
            "wait for it to finish, or write to another file"
        )
        assert staged(out) == work and out.read_bytes() == before
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert list_h5_names(out) == [f"{i:02d}.png" for i in range(24)]
    assert litter(out) == []


def test_a_second_matcher_fails_at_once(tmp_path):
    features = sift_features(tmp_path / "feats.h5", images(tmp_path / "images", 20), 200)
    out = tmp_path / "matches.h5"
    args = [*GIFT, "match", str(features), "-o", str(out), "-q"]  # -q: nothing fills the pipe
    first = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: lock_owner(out) == first.pid, first)
        first.send_signal(signal.SIGSTOP)
        second = subprocess.run(args, capture_output=True, text=True, timeout=300)
        assert second.returncode == 1
        assert f"Error: {out}: another gift process (pid {first.pid})" in second.stderr
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    with h5py.File(out, "r") as f:
        assert sum(len(group) for group in f.values()) == 190
    assert litter(out) == []


def test_two_writers_started_together_lose_nothing(weights_env, tmp_path):
    """The reported case: two extracts started at once into one new output."""
    root = images(tmp_path / "images", 12)
    out = tmp_path / "feats.h5"
    args = [str(a) for a in (*GIFT, "extract", root, "-o", out, *LEARNED)]
    runs = [subprocess.Popen(args, env=weights_env, stderr=subprocess.PIPE, text=True)]
    runs.append(subprocess.Popen(args, env=weights_env, stderr=subprocess.PIPE, text=True))
    for run in runs:
        _, err = run.communicate(timeout=300)
        # the later one either found the output busy or had nothing left to do
        assert run.returncode == 0 or "is writing it" in err.splitlines()[-1], err
    assert 0 in [run.returncode for run in runs]
    assert list_h5_names(out) == list_images(root)
    for name in list_h5_names(out):
        assert len(read_features(out, name).keypoints) > 0
    assert litter(out) == []


def test_the_lock_is_exclusive_and_leaves_no_file(tmp_path):
    out = tmp_path / "out.h5"
    with OutputLock(out):
        assert (tmp_path / "out.h5.lock").read_text() == f"{os.getpid()}\n"
        with pytest.raises(OutputBusyError, match=rf"this process \(pid {os.getpid()}\)"):
            OutputLock(out)
    assert not (tmp_path / "out.h5.lock").exists()
    (tmp_path / "out.h5.lock").write_text(f"{dead_pid()}\n")  # left by a killed owner
    OutputLock(out).release()
    assert not (tmp_path / "out.h5.lock").exists()


# --- kills and interrupts -----------------------------------------------------------------


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "resume"])
def test_killed_run_leaves_valid_output_and_resumes(weights_env, tmp_path, existing):
    root = images(tmp_path / "images", 24)
    out = tmp_path / "feats.h5"
    args = [str(a) for a in (*GIFT, "extract", root, "-o", out, *LEARNED)]
    if existing:  # a complete earlier run on the first 4 images
        (tmp_path / "first.txt").write_text("\n".join(f"{i:02d}.png" for i in range(4)))
        subprocess.run(
            [*args, "--image-list", str(tmp_path / "first.txt")], env=weights_env, check=True
        )
        done_before = {n: read_features(out, n).descriptors for n in list_h5_names(out)}
    proc = subprocess.Popen(args, env=weights_env, stderr=subprocess.PIPE)
    kill_when(lambda: len(staged(out)) >= 3, proc)
    assert len(staged(out)) < 24 - (4 if existing else 0)
    if existing:  # the earlier output is intact
        assert list_h5_names(out) == sorted(done_before)
        for name, desc in done_before.items():
            np.testing.assert_array_equal(read_features(out, name).descriptors, desc)
    elif out.exists():
        for name in list_h5_names(out):
            assert read_features(out, name).image_size == (96, 64)
    rerun = subprocess.run(args, env=weights_env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert list_h5_names(out) == [f"{i:02d}.png" for i in range(24)]
    for name in list_h5_names(out):
        assert len(read_features(out, name).keypoints) > 0
    assert litter(out) == []


def test_ctrl_c_keeps_what_is_done_says_so_and_exits_130(weights_env, tmp_path):
    root = images(tmp_path / "images", 24)
    out = tmp_path / "feats.h5"
    args = [str(a) for a in (*GIFT, "extract", root, "-o", out, *LEARNED)]
    err = interrupt_when(lambda: len(staged(out)) >= 3, terminal_run(args, env=weights_env))
    saved = re.search(rf"{out}: (\d+) more image\(s\) saved \((\d+) in all\)", err)
    assert saved and saved.group(1) == saved.group(2), err
    count = int(saved.group(1))
    assert 3 <= count < 24 and len(list_h5_names(out)) == count
    assert litter(out) == []
    rerun = subprocess.run(args[:-1], env=weights_env, capture_output=True, text=True)
    assert rerun.returncode == 0 and f"skipped {count} already done" in rerun.stderr
    assert len(list_h5_names(out)) == 24


def matched_pairs(path: Path) -> dict[tuple[str, str], np.ndarray]:
    """Every pair of a matches file with its match indices."""
    with h5py.File(path, "r") as f:
        return {(n0, n1): f[n0][n1]["matches0"][()] for n0 in f for n1 in f[n0]}


def start_match(features: Path, out: Path) -> subprocess.Popen:
    """``gift match`` as its own process (:func:`terminal_run`)."""
    return terminal_run([*GIFT, "match", str(features), "-o", str(out), "-q"])


@pytest.fixture(scope="module")
def many_features(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(features of 40 images, their exhaustive matches made in one uninterrupted run)."""
    root = tmp_path_factory.mktemp("many")
    features = sift_features(root / "feats.h5", images(root / "images", 40), 200)
    straight = root / "straight.h5"
    assert gift("match", features, "-o", straight, "-q").exit_code == 0
    return features, straight


def test_killed_match_leaves_valid_output_and_resumes_to_the_same_matches(many_features, tmp_path):
    features, straight = many_features
    out = tmp_path / "matches.h5"
    kill_when(lambda: len(staged(out)) >= 20, start_match(features, out))
    before = matched_pairs(out) if out.exists() else {}  # what commits reached it is whole
    assert len(before) + len(staged(out)) < 780
    rerun = gift("match", features, "-o", out)
    assert rerun.exit_code == 0, rerun.output
    counts = re.search(r"matched (\d+) pair\(s\).*skipped (\d+) already done", rerun.stderr)
    assert counts, rerun.stderr
    matched, skipped = int(counts.group(1)), int(counts.group(2))
    assert skipped >= max(20, len(before)) and matched + skipped == 780
    expected, resumed = matched_pairs(straight), matched_pairs(out)
    assert sorted(resumed) == sorted(expected) and len(resumed) == 780
    for pair, indices in expected.items():
        np.testing.assert_array_equal(resumed[pair], indices, err_msg=str(pair))
    assert litter(out) == []


def test_ctrl_c_of_match_keeps_what_is_done_says_so_and_exits_130(many_features, tmp_path):
    features, _ = many_features
    out = tmp_path / "matches.h5"
    err = interrupt_when(lambda: len(staged(out)) >= 20, start_match(features, out))
    saved = re.search(rf"{out}: (\d+) more pair\(s\) saved \((\d+) in all\)", err)
    assert saved, err
    count = int(saved.group(2))
    assert 20 <= count < 780 and len(matched_pairs(out)) == count
    assert litter(out) == []
    rerun = gift("match", features, "-o", out)
    assert rerun.exit_code == 0 and f"skipped {count} already done" in rerun.stderr
    assert len(matched_pairs(out)) == 780


def ctrl_c_in_a_c_call(message: str) -> SystemError:
    """What Ctrl-C inside a C extension's call (numpy reading a file) raises."""
    error = SystemError("<built-in function fromfile> returned a result with an exception set")
    error.__cause__ = KeyboardInterrupt(message)
    return error


@pytest.mark.parametrize(
    "fault",
    [KeyboardInterrupt, ctrl_c_in_a_c_call, RuntimeError],
    ids=["ctrl-c", "ctrl-c-in-c-call", "bug"],
)
def test_an_unfinished_overwrite_keeps_the_old_outputs(tmp_path, monkeypatch, fault):
    root = images(tmp_path / "images", 5)
    out, db = tmp_path / "feats.h5", tmp_path / "db.db"
    assert gift("extract", root, "-o", out, "--database", db, *SIFT).exit_code == 0
    before_h5, before_db = out.read_bytes(), db.read_bytes()
    describe, calls = SIFTDescriptor.describe, []

    def faulty(self, image, keypoints):
        calls.append(1)
        if len(calls) == 3:
            raise fault("injected")
        return describe(self, image, keypoints)

    monkeypatch.setattr(SIFTDescriptor, "describe", faulty)
    args = ["extract", root, "-o", out, "--database", db, *SIFT, "--max-keypoints", "10"]
    result = gift(*args, "--overwrite")
    if fault is not RuntimeError:
        assert error_line(result, 130) == INTERRUPTED
        assert f"{out}: left as it was (--overwrite did not finish); 2 new image(s)" in (
            result.stderr
        )
        assert f"{db}: left as it was (--overwrite did not finish)" in result.stderr
    else:  # a bug is not dressed up as bad input: its traceback stays
        assert result.exit_code == 1 and isinstance(result.exception, RuntimeError)
    assert out.read_bytes() == before_h5 and db.read_bytes() == before_db
    assert litter(db) == [] and len(staged(out)) == 2
    monkeypatch.undo()
    # Without --overwrite the features file's overwrite is finished; the database
    # refuses to mix settings and needs a new --overwrite run.
    assert "was made with detector_config" in error_line(gift(*args))
    result = gift("extract", root, "-o", out, "--descriptor", "sift", "--max-keypoints", "10")
    assert result.exit_code == 0, result.output
    assert "2 of 5 images already done" in result.stderr
    assert {len(read_features(out, n).keypoints) for n in list_h5_names(out)} == {10}
    assert litter(out) == []


def test_a_failed_match_does_not_verify_and_a_rerun_does(tmp_path, posed_scene, monkeypatch):
    db = tmp_path / "db.db"
    args = ("--descriptor", "sift", "--max-keypoints", "300", "-q")
    assert gift("extract", posed_scene / "images", "--database", db, *args).exit_code == 0
    verified, match, calls = [], match_features.mutual_nn_match, []
    real_verify = colmap_sinks.verify_database
    monkeypatch.setattr(colmap_sinks, "verify_database", lambda *a: verified.append(a))

    def faulty(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("injected")
        return match(*args, **kwargs)

    monkeypatch.setattr(match_features, "mutual_nn_match", faulty)
    result = gift("match", "--database", db, "-q")
    assert isinstance(result.exception, RuntimeError) and verified == []
    assert f"{db}: 2 more pair(s) matched and saved, not yet verified" in result.stderr
    with pycolmap.Database.open(str(db)) as database:
        assert database.num_matched_image_pairs() == 2
    monkeypatch.setattr(match_features, "mutual_nn_match", match)
    monkeypatch.setattr(colmap_sinks, "verify_database", real_verify)
    result = gift("match", "--database", db)
    assert result.exit_code == 0 and "skipped 2 already done" in result.stderr
    with pycolmap.Database.open(str(db)) as database:
        assert database.num_matched_image_pairs() == 10
        assert database.num_verified_image_pairs() == 10


def test_a_full_disk_fails_in_one_line_and_keeps_what_was_done(tmp_path, monkeypatch):
    root = images(tmp_path / "images", 4)
    out = tmp_path / "feats.h5"
    savez, calls = np.savez, []

    def full(file, **arrays):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(file.name))
        savez(file, **arrays)

    monkeypatch.setattr(staged_h5.np, "savez", full)
    line = error_line(gift("extract", root, "-o", out, *SIFT))
    where = re.escape(f"{out}.staging/")
    assert re.fullmatch(rf"Error: {where}\w+\.npz\.tmp: No space left on device", line), line
    assert list_h5_names(out) == ["00.png", "01.png"]  # committed on the way out
    monkeypatch.undo()
    assert gift("extract", root, "-o", out, *SIFT).exit_code == 0
    assert len(list_h5_names(out)) == 4 and litter(out) == []


# --- unusable outputs and inputs -----------------------------------------------------------


@pytest.mark.parametrize("case", ["not-hdf5", "truncated", "empty-meta", "garbage-meta"])
def test_unusable_outputs_fail_in_one_line_and_are_left_alone(tmp_path, case):
    root = images(tmp_path / "images", 2)
    out = tmp_path / "feats.h5"
    meta = tmp_path / "feats.h5.staging" / "meta.json"
    if case == "not-hdf5":
        out.write_text("my notes\n")
        expected = f"Error: {out}: not an HDF5 file; pass --overwrite to replace it"
    elif case == "truncated":
        sift_features(tmp_path / "whole.h5", root)
        out.write_bytes((tmp_path / "whole.h5").read_bytes()[:1500])
        expected = f"Error: {out}: cannot read this HDF5 file, truncated or corrupt?"
    else:
        meta.parent.mkdir()
        meta.write_bytes(b"{}" if case == "empty-meta" else b"\xff\x00garbage")
        expected = f"Error: {meta}: unreadable staging metadata ("
    kept = {p: p.read_bytes() for p in (out, meta) if p.exists()}
    assert error_line(gift("extract", root, "-o", out, *SIFT)).startswith(expected)
    assert {p: p.read_bytes() for p in kept} == kept
    assert not (tmp_path / "feats.h5.lock").exists()
    assert gift("extract", root, "-o", out, *SIFT, "--overwrite").exit_code == 0
    assert list_h5_names(out) == ["00.png", "01.png"] and litter(out) == []


def test_outputs_under_a_file_fail_in_one_line(tmp_path, scene_matches):
    features, matches = scene_matches
    root = images(tmp_path / "images", 2)
    (tmp_path / "notes").write_text("a file, not a folder")
    bad = tmp_path / "notes" / "sub"
    message = f"cannot make the folder {bad}: {tmp_path / 'notes'} is a file"
    for args in [
        ("extract", root, "-o", bad / "f.h5", *SIFT),
        ("extract", root, "--database", bad / "d.db", *SIFT),
        ("pairs", features, "-o", bad / "p.txt"),
        ("match", features, "-o", bad / "m.h5", "-q"),
        ("import-colmap", features, matches, "--database", bad / "d.db", "-q"),
    ]:
        line = error_line(gift(*args))
        assert line.startswith(f"Error: {bad}/") and line.endswith(message), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "notes"]


def gift_unprivileged(*args) -> tuple[int, str]:
    """``(exit status, stderr)`` of ``gift ARGS`` run by a user who owns nothing: in this
    process, or, for root (who writes into any folder), in a forked child that first
    drops to the unprivileged ``nobody`` (uid and gid 65534)."""
    if os.geteuid() != 0:
        result = gift(*args)
        return result.exit_code, result.stderr
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report through the pipe, never return into pytest
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            result = gift(*args)
            os.write(write, f"{result.exit_code}\n{result.stderr}".encode())
        finally:
            os._exit(0)
    os.close(write)
    with os.fdopen(read) as pipe:
        code, _, stderr = pipe.read().partition("\n")
    os.waitpid(pid, 0)
    return int(code), stderr


def test_a_read_only_folder_fails_in_one_line(tmp_path):
    root = images(tmp_path / "images", 2)
    # the folders on the way must be open to the unprivileged user: not pytest's own
    base = Path(tempfile.mkdtemp(prefix="gift-read-only-"))
    try:
        base.chmod(0o755)
        locked = base / "locked"
        locked.mkdir(mode=0o555)
        for args in [("-o", locked / "f.h5"), ("--database", locked / "d.db")]:
            code, stderr = gift_unprivileged("extract", root, *args, *SIFT)
            assert code == 1, stderr
            assert stderr.splitlines()[-1] == (
                f"Error: {args[1]}: the folder {locked} is not writable"
            )
        assert list(locked.iterdir()) == []
    finally:
        shutil.rmtree(base)


def test_pairs_of_a_single_image_fail_at_pairs(tmp_path):
    root = images(tmp_path / "images", 1)
    features = sift_features(tmp_path / "feats.h5", root)
    (tmp_path / "list.txt").write_text("00.png\n")
    out = tmp_path / "pairs.txt"
    for source in (root, features, tmp_path / "list.txt"):
        for mode in ([], ["--sequential", "3"]):
            line = error_line(gift("pairs", source, "-o", out, *mode))
            assert line == f"Error: {source}: only one image (00.png): a pair needs two"
            assert not out.exists()


def test_device_cuda_without_a_gpu_fails_in_one_line(tmp_path, monkeypatch, scene_matches):
    features, _ = scene_matches
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    root = images(tmp_path / "images", 2)
    out = tmp_path / "out"
    for args in [
        ("extract", root, "-o", out / "f.h5", *SIFT),
        ("match", features, "-o", out / "m.h5", "-q"),
        ("pose-eval", features.parent, "--output-dir", out / "pose", "--features", features, "-q"),
        ("bench", "pck", Path(__file__).parent / "data", "--json", out / "b.json", "-q"),
        ("bench", "sweep", root, "--output-dir", out / "sweep", "-q"),
        ("train", root, "-o", out / "w.pt", "--run-dir", out / "run", "-q"),
    ]:
        line = error_line(gift(*args, "--device", "cuda"))
        assert line == "Error: --device cuda was asked for, but torch sees no CUDA device", args
        assert not out.exists() or list(out.rglob("*.*")) == [], args


def test_missing_output_folders_are_created_by_every_command(tmp_path, posed_scene, scene_matches):
    features, matches = scene_matches
    scene, new = posed_scene / "images", tmp_path / "new"
    steps = [
        ("extract", scene, "-o", new / "a/f.h5", "--database", new / "b/d.db", *SIFT),
        ("pairs", features, "-o", new / "c/p.txt"),
        ("match", features, "--pairs", new / "c/p.txt", "-o", new / "d/m.h5", "-q"),
        ("import-colmap", features, matches, "--database", new / "e/d.db", "--single-camera",
         "-q"),
        ("reconstruct", "--database", new / "e/d.db", "--image-dir", scene, "--output-dir",
         new / "f/model", "-q"),
        ("viz", "keypoints", scene, features, "view00.png", "-o", new / "g/k.png"),
    ]  # fmt: skip
    for args in steps:
        result = gift(*args)
        assert result.exit_code == 0, (args, result.output)
    made = ["a/f.h5", "b/d.db", "c/p.txt", "d/m.h5", "e/d.db", "f/model", "g/k.png"]
    assert all((new / path).exists() for path in made)


def test_unreadable_inputs_are_named(tmp_path, scene_matches):
    features, matches = scene_matches
    (tmp_path / "garbage.h5").write_bytes(b"\x89\xff\x00 not hdf5")
    (tmp_path / "names.h5").write_text("view00.png\nview01.png\n")
    (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00\x01")
    (tmp_path / "truncated.h5").write_bytes(features.read_bytes()[:2000])
    (tmp_path / "corrupt.h5").write_bytes(matches.read_bytes()[:2000])
    (tmp_path / "ghosts.txt").write_text("view00.png ghost.png\n")
    (tmp_path / "self.txt").write_text("view00.png view00.png\n")
    p, db = tmp_path / "p.txt", tmp_path / "d.db"
    cases = {
        ("pairs", tmp_path / "garbage.h5", "-o", p): "garbage.h5: not an HDF5 file",
        ("pairs", tmp_path / "names.h5", "-o", p): "names.h5: not an HDF5 file",
        ("pairs", tmp_path / "binary.txt", "-o", p): "binary.txt: not a text list of image names",
        ("match", tmp_path / "truncated.h5", "-o", tmp_path / "m.h5"): (
            "truncated.h5: cannot read this HDF5 file, truncated or corrupt?"
        ),
        ("match", features, "--pairs", tmp_path / "binary.txt", "-o", tmp_path / "m.h5"): (
            "binary.txt: not a text pairs file"
        ),
        ("match", features, "--pairs", tmp_path / "self.txt", "-o", tmp_path / "m.h5"): (
            "self.txt: only self-pairs (an image with itself): nothing to match"
        ),
        ("import-colmap", features, tmp_path / "corrupt.h5", "--database", db): (
            "corrupt.h5: cannot read this HDF5 file"
        ),
        ("import-colmap", features, matches, "--pairs", tmp_path / "ghosts.txt", "--database",
         db): f"ghosts.txt: 1 image(s) not in {features}: ghost.png",
    }  # fmt: skip
    for args, message in cases.items():
        line = error_line(gift(*args))
        assert line.startswith(f"Error: {tmp_path}/") and message in line, (args, line)
    assert sorted(p.name for p in tmp_path.glob("[mpd].*")) == []  # nothing written


def test_debug_shows_the_traceback(tmp_path):
    (tmp_path / "empty").mkdir()
    args = ["extract", tmp_path / "empty", "-o", tmp_path / "f.h5"]
    assert error_line(gift(*args)).endswith("no images found (looked for jpg, png, ppm, ...)")
    for result in (gift("--debug", *args), gift(*args, env={"GIFT_DEBUG": "1"})):
        assert result.exit_code == 1 and isinstance(result.exception, ImageError)


# --- litter ----------------------------------------------------------------------------------


def test_failed_extracts_leave_nothing(tmp_path):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "f.h5"
    for folder in ("empty", "missing"):
        line = error_line(gift("extract", tmp_path / folder, "-o", out, *SIFT))
        assert line.startswith(f"Error: {tmp_path / folder}: ")
        assert litter(out) == [] and not out.exists()


def test_temporaries_of_killed_runs_are_removed_by_the_next(tmp_path, posed_scene, scene_matches):
    features, matches = scene_matches
    dead, alive = dead_pid(), os.getppid()
    db, model, out, db2 = (tmp_path / n for n in ("db.db", "model", "feats.h5", "x.db"))
    for path in (db, db2):
        for suffix in ("", "-wal", "-shm"):
            Path(f"{path}.tmp-{dead}{suffix}").write_bytes(b"half a database")
    Path(f"{db}.tmp-{alive}").write_bytes(b"another run's work in progress")
    (tmp_path / f"model.tmp-{dead}").mkdir()
    (tmp_path / f"model.tmp-{dead}" / "cameras.bin").write_bytes(b"half a model")
    Path(f"{out}.tmp-{dead}").write_bytes(b"half a commit")
    Path(f"{out}.lock").write_text(f"{dead}\n")
    args = ("import-colmap", features, matches, "--database", db, "--single-camera", "-q")
    assert gift(*args).exit_code == 0
    assert litter(db) == [f"db.db.tmp-{alive}"]
    scene = posed_scene / "images"
    assert (
        gift(
            "reconstruct", "--database", db, "--image-dir", scene, "--output-dir", model, "-q"
        ).exit_code
        == 0
    )
    assert litter(model) == []
    assert gift("extract", scene, "-o", out, "--database", db2, *SIFT).exit_code == 0
    assert litter(out) == [] and litter(db2) == []


# --- memory -----------------------------------------------------------------------------------


def test_memory_guard_refuses_with_the_resize_max_that_fits(weights_env, tmp_path):
    root = tmp_path / "images"
    write_image(root / "big.png", make_texture(480, 640, seed=1))
    write_image(root / "small.png", make_texture(120, 160, seed=2))
    out = tmp_path / "f.h5"
    args = ["extract", root, "-o", out, "--descriptor", "gift"]
    args += ["--resize-max", "0", "--max-memory", "0.4", "-q"]
    result = gift(*args)
    assert error_line(result) == "Error: 1 image(s) failed: big.png"
    refused = [ln for ln in result.stderr.splitlines() if "big.png" in ln][0]
    side = DescribeCost("gift", max_keypoints=4096).fitting_side(640, 480, int(0.4 * GB))
    assert refused == (
        f"gift: error: {root / 'big.png'}: describing it with gift at 640x480 px needs about "
        f"0.7 GB, more than the 0.4 GB available; use --resize-max {side} or less "
        "(about 1.80 GB per megapixel)"
    )
    assert list_h5_names(out) == ["small.png"]
    args[args.index("0")] = str(side)
    assert gift(*args, "--overwrite").exit_code == 0
    assert read_attrs(out)["resize_max"] == side == 460


def test_an_image_out_of_gpu_memory_fails_alone(tmp_path, monkeypatch):
    root = images(tmp_path / "images", 3)
    describe = SIFTDescriptor.describe

    def tight(self, image, keypoints):
        if image.sum() == read_image(root / "01.png").sum():
            raise torch.OutOfMemoryError("CUDA out of memory")
        return describe(self, image, keypoints)

    monkeypatch.setattr(SIFTDescriptor, "describe", tight)
    result = gift("extract", root, "-o", tmp_path / "f.h5", *SIFT)
    assert error_line(result) == "Error: 1 image(s) failed: 01.png"
    assert (
        f"gift: error: {root / '01.png'}: out of GPU memory describing it at 96x64 px; "
        "use a smaller --resize-max" in result.stderr
    )
    assert list_h5_names(tmp_path / "f.h5") == ["00.png", "02.png"]


def test_memory_estimates_and_what_is_available(tmp_path):
    cost = describe_cost(make_detector("grid", grid_step=4), load_descriptor("sift"))
    assert cost.keypoints_per_megapixel == 62500
    assert cost.estimate(2000, 1000) == pytest.approx(0.1e9 + 0.5e9 + 2000 * 125000)
    side = cost.fitting_side(6000, 4000, int(2 * GB))
    fits, too_big = (resized_size(6000, 4000, s) for s in (side, side + 10))
    assert cost.estimate(*fits) <= 2 * GB < cost.estimate(*too_big)
    with pytest.raises(MemoryBudgetError, match=rf"use --resize-max {side} or less"):
        cost.check(Path("x.jpg"), 6000, 4000, None, int(2 * GB))
    cost.check(Path("x.jpg"), 6000, 4000, side, int(2 * GB))
    meminfo, cgroup = tmp_path / "meminfo", tmp_path / "cgroup"
    meminfo.write_text("MemTotal: 8000000 kB\nMemAvailable: 4000000 kB\n")
    cgroup.mkdir()
    assert available_bytes(meminfo, cgroup) == 4_096_000_000  # not in a container
    (cgroup / "memory.max").write_text("3000000000\n")
    (cgroup / "memory.current").write_text("1000000000\n")
    assert available_bytes(meminfo, cgroup) == 2_000_000_000
    (cgroup / "memory.max").write_text("max\n")
    assert available_bytes(meminfo, cgroup) == 4_096_000_000


# --- names and reruns --------------------------------------------------------------------------


def test_names_pairs_files_cannot_hold_are_refused_at_extract(tmp_path):
    root = images(tmp_path / "images", 2)
    write_image(root / "my photo.png", make_texture(64, 96, seed=7))
    out = tmp_path / "f.h5"
    result = gift("extract", root, "-o", out, *SIFT)
    assert error_line(result) == "Error: 1 image(s) failed: my photo.png"
    assert f"gift: error: {root / 'my photo.png'}: the name has whitespace" in result.stderr
    assert list_h5_names(out) == ["00.png", "01.png"]
    assert gift("pairs", out, "-o", tmp_path / "p.txt").exit_code == 0


@pytest.mark.parametrize(
    ("listed", "message"),
    [
        ("../x.png\n", "names must be relative to the image folder, without '..': ../x.png"),
        ("/etc/x.png\n", "names must be relative to the image folder, without '..': /etc/x.png"),
        ("00.png\n01.png\n./00.png\n", "image names listed twice: 00.png"),
    ],
)
def test_image_lists_stay_inside_the_folder_and_name_each_image_once(tmp_path, listed, message):
    root = images(tmp_path / "images", 2)
    image_list = tmp_path / "list.txt"
    image_list.write_text(listed)
    out = tmp_path / "f.h5"
    line = error_line(gift("extract", root, "-o", out, "--image-list", image_list, *SIFT))
    assert line == f"Error: {image_list}: {message}"
    assert litter(out) == [] and not out.exists()


def test_a_rerun_with_nothing_to_do_rewrites_nothing(tmp_path):
    root = images(tmp_path / "images", 3)
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    assert gift("extract", root, "-o", feats, *SIFT).exit_code == 0
    assert gift("match", feats, "-o", matches, "-q").exit_code == 0
    before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (feats, matches)}
    time.sleep(0.01)
    assert gift("extract", root, "-o", feats, *SIFT).exit_code == 0
    assert gift("match", feats, "-o", matches, "-q").exit_code == 0
    assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in before} == before
    assert litter(feats) == [] and litter(matches) == []


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_swallowed_by_a_finaliser_surfaces_at_the_next_step():
    class SignalsOnCollection:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):  # the handler runs here, and its exception is ignored
                pass

    seen = []
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # ignored in a nohup job
    try:
        with (
            sticky_interrupts(),
            pytest.raises(KeyboardInterrupt),
            progress_bar(range(5), "steps", enabled=False) as steps,
        ):
            for step in steps:
                seen.append(step)
                if step == 1:
                    SignalsOnCollection()  # collected at once
        assert seen == [0, 1]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with sticky_interrupts():  # an ignored Ctrl-C stays ignored
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
