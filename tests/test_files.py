"""
Dataset files: temporary files of killed writers do not accumulate, and reading something that is not a dataset
says what a dataset file is.
"""

import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
import sb3_mistransfer.dataset as dataset_module
from sb3_mistransfer import MISGPOMDP, Component, TrajectoryDataset
from sb3_mistransfer.common import files
from sb3_mistransfer.common.files import atomic_write, stale_temporaries


def _dataset(n: int, seed: int) -> TrajectoryDataset:
    """``n`` episodes of 200 steps of incompressible random arrays (12 kB per episode once saved)."""
    rng = np.random.default_rng(seed)
    meta = Component("demo/Env-v0", {}, "LinearPolicy", {}, np.zeros(4))
    obs = rng.normal(size=(n, 200, 4))
    return TrajectoryDataset(
        obs, rng.normal(size=(n, 200, 1)), rng.normal(size=(n, 200)), obs + 1.0,
        np.full(n, 200), np.zeros(n, bool), np.ones(n, bool), np.zeros(n, int), [meta],
    )  # fmt: skip


class _SlowStream:
    """A binary stream that writes at about 20 MB/s, so that a parent can kill the writer mid-write."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def write(self, data: bytes) -> int:
        self._stream.write(data)
        time.sleep(len(data) / 20e6)
        return len(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def _save_small_then_large(path: Path, n: int, small_saved: Any) -> None:
    """The child: save a small dataset to ``path``, then a large one through a slowed stream (the real save code)."""
    _dataset(3, seed=0).save(path)
    small_saved.set()
    write = files.atomic_write
    dataset_module.atomic_write = lambda target, writer: write(target, lambda stream: writer(_SlowStream(stream)))
    _dataset(n, seed=1).save(path)


def _writer(path: Path, n: int = 1000) -> Any:
    """Start the child (forked: it has the test's imports already) and wait until its small save is done."""
    context = multiprocessing.get_context("fork")
    small_saved = context.Event()
    child = context.Process(target=_save_small_then_large, args=(path, n, small_saved))
    child.start()
    assert small_saved.wait(timeout=60), "the writer never saved its small dataset"
    return child


def _temporaries(folder: Path, name: str) -> list[Path]:
    return sorted(folder.glob(f".{name}.*.tmp"))


def _wait_for_temporary(path: Path, child: Any, size: float) -> None:
    deadline = time.monotonic() + 60
    while not any(p.stat().st_size > size for p in _temporaries(path.parent, path.name) if p.exists()):
        assert child.is_alive(), "the writer finished before it could be caught mid-write"
        assert time.monotonic() < deadline, "the writer never started its large save"
        time.sleep(0.005)


def _kill_mid_write(path: Path) -> None:
    """Start a large save of ``path`` in a child process and ``kill -9`` it once its temporary file holds 1 MB."""
    child = _writer(path)
    _wait_for_temporary(path, child, 1e6)
    os.kill(child.pid, signal.SIGKILL)
    child.join(timeout=60)
    assert child.exitcode == -signal.SIGKILL


def test_temporaries_of_killed_saves_are_removed_by_the_next_save(tmp_path: Path) -> None:
    path = tmp_path / "data.npz"
    _kill_mid_write(path)
    assert TrajectoryDataset.load(path).n_trajectories == 3  # the file is intact: the small dataset
    first = _temporaries(tmp_path, "data.npz")
    assert len(first) == 1 and first[0].stat().st_size > 2e6  # what used to be left behind for good
    assert stale_temporaries(path) == first
    _kill_mid_write(path)  # this writer's first (small) save removed the first one, then it was killed too
    second = _temporaries(tmp_path, "data.npz")
    assert len(second) == 1 and second != first
    other = tmp_path / "other.npz"
    TrajectoryDataset.load(path).save(other)  # a save of another file leaves it alone
    assert _temporaries(tmp_path, "data.npz") == second
    TrajectoryDataset.load(path).save(path)  # the next save of the same file removes it
    assert _temporaries(tmp_path, "data.npz") == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz", "other.npz"]
    assert TrajectoryDataset.load(path).n_trajectories == 3


def test_a_running_writer_keeps_its_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "data.npz"
    child = _writer(path)
    try:
        _wait_for_temporary(path, child, 0)
        assert stale_temporaries(path) == []  # its process runs: not stale
        TrajectoryDataset.load(path).save(path)  # a concurrent save of the same file
        assert len(_temporaries(tmp_path, "data.npz")) == 1
        child.join(timeout=120)  # ... and the slow writer still completes
        assert child.exitcode == 0
    finally:
        if child.is_alive():
            child.kill()
    assert TrajectoryDataset.load(path).n_trajectories == 1000
    assert _temporaries(tmp_path, "data.npz") == []


def test_temporaries_of_other_files_and_hosts_are_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "data.npz"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    others = [
        tmp_path / f".data.npz.00000000.{dead_pid}.abcdefgh.tmp",  # another host
        tmp_path / ".data.npz.old.tmp",  # not named by atomic_write
        tmp_path / f".other.npz.{_host()}.{dead_pid}.abcdefgh.tmp",  # another file
    ]
    stale = tmp_path / f".data.npz.{_host()}.{dead_pid}.abcdefgh.tmp"
    for file in [*others, stale]:
        file.write_bytes(b"partial")
    assert stale_temporaries(path) == [stale]
    atomic_write(path, lambda stream: stream.write(b"content"))
    assert path.read_bytes() == b"content"
    assert sorted(p for p in tmp_path.iterdir() if p != path) == sorted(others)


def _host() -> str:
    return files._HOST


# -- what a dataset file must be -----------------------------------------------------------------------------------

WHAT_IT_MUST_BE = (
    r"a TrajectoryDataset file is the \.npz archive .* written by TrajectoryDataset\.save or MISGPOMDP\.save_dataset"
)


def test_a_text_file_named_npz(tmp_path: Path) -> None:
    path = tmp_path / "notes.npz"
    path.write_text("these are my notes, not an archive\n")
    for load in (TrajectoryDataset.load, lambda p: MISGPOMDP("mistransfer/LQG1D-v0", sources=p)):
        with pytest.raises(
            ValueError, match=rf"notes\.npz is not a readable TrajectoryDataset archive .*{WHAT_IT_MUST_BE}"
        ) as info:
            load(path)
        assert "pickle" not in str(info.value)


def test_a_missing_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=rf"no dataset file '.*missing' \(nor missing\.npz\): {WHAT_IT_MUST_BE}"):
        TrajectoryDataset.load(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=rf"no dataset file '.*gone\.npz': {WHAT_IT_MUST_BE}"):
        TrajectoryDataset.load(str(tmp_path / "gone.npz"))


def test_a_folder_and_other_numpy_files(tmp_path: Path) -> None:
    with pytest.raises(IsADirectoryError, match=rf"is a folder, not a dataset file: {WHAT_IT_MUST_BE}"):
        TrajectoryDataset.load(tmp_path)
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(ValueError, match=rf"array\.npy is not a readable TrajectoryDataset archive .*{WHAT_IT_MUST_BE}"):
        TrajectoryDataset.load(tmp_path / "array.npy")
    np.savez(tmp_path / "arrays.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match=rf"arrays\.npz is not a TrajectoryDataset archive: missing .*{WHAT_IT_MUST_BE}"):
        TrajectoryDataset.load(tmp_path / "arrays.npz")
    # a well-formed dataset still loads, even an empty one
    empty = TrajectoryDataset(
        np.zeros((0, 2, 1)), np.zeros((0, 2, 1)), np.zeros((0, 2)), np.zeros((0, 2, 1)), [], [], [], [], []
    )
    assert len(TrajectoryDataset.load(empty.save(tmp_path / "empty.npz"))) == 0
