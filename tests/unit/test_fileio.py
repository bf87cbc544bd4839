"""mcnd.fileio's atomic writes: the tmp file is fsynced before the rename, the folder after
it (so the rename survives a power cut), and every atomic writer goes through it."""

import os
import stat

import numpy as np
import pytest

from mcnd import fileio
from mcnd.mesh.extract import Mesh


@pytest.fixture
def syncs(monkeypatch):
    """What was fsynced and renamed, in order: ("file", ino), ("dir", ino), ("replace", dst)."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        st = os.fstat(fd)
        events.append(("dir" if stat.S_ISDIR(st.st_mode) else "file", st.st_ino))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.fspath(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return events


def _check(events, path):
    folder = os.stat(path.parent).st_ino
    assert [e[0] for e in events] == ["file", "replace", "dir"], events
    assert events[0][1] == os.stat(path).st_ino  # the tmp file became path
    assert events[1][1] == os.fspath(path)
    assert events[2][1] == folder


def test_write_atomic_fsyncs_the_folder_after_the_rename(tmp_path, syncs):
    path = tmp_path / "state.json"
    fileio.write_atomic(path, b"{}")
    assert path.read_bytes() == b"{}"
    _check(syncs, path)
    assert os.listdir(path.parent) == ["state.json"]


def test_a_failed_write_leaves_the_old_file_and_syncs_nothing(tmp_path, syncs):
    path = tmp_path / "x.bin"
    path.write_bytes(b"old")

    def write(f):
        f.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fileio.write_atomic_with(path, write)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["x.bin"]
    assert syncs == []


def test_write_ply_is_atomic_with_the_umask_mode(tmp_path, syncs):
    old = os.umask(0o022)
    try:
        path = tmp_path / "mesh.ply"
        Mesh(np.eye(3), np.array([[0, 1, 2]], np.int32), np.ones((3, 3))).write_ply(path)
    finally:
        os.umask(old)
    _check(syncs, path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644  # as open() gives, not mkstemp's 600
    assert os.listdir(tmp_path) == ["mesh.ply"]


def test_make_dirs_fsyncs_each_new_folder_into_its_parent(tmp_path, syncs):
    new = tmp_path / "runs" / "r1" / "agent1"
    assert fileio.make_dirs(new) == new and new.is_dir()
    ino = [os.stat(p).st_ino for p in (tmp_path, tmp_path / "runs", tmp_path / "runs" / "r1")]
    assert syncs == [("dir", i) for i in ino]  # parents first, each into its own parent
    syncs.clear()
    fileio.make_dirs(new)  # there already: no fsync
    assert syncs == []
    (tmp_path / "f").write_bytes(b"")
    with pytest.raises(FileExistsError):
        fileio.make_dirs(tmp_path / "f")
    with pytest.raises(NotADirectoryError):
        fileio.make_dirs(tmp_path / "f" / "sub")


def test_the_first_write_into_a_new_run_folder_makes_the_folder_durable(tmp_path, syncs):
    path = tmp_path / "run" / "state.json"
    fileio.write_atomic(path, b"{}")
    # the new folder into tmp_path, then the file, its rename, its folder
    assert syncs[0] == ("dir", os.stat(tmp_path).st_ino)
    _check(syncs[1:], path)
