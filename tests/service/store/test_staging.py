"""Staging folders are owned through a ``flock``: a sweep removes the folders no live holder locks, nothing else."""

from __future__ import annotations

import os
import uuid

from service.store.artifacts import ArtifactStore


def test_a_sweep_removes_only_unlocked_upload_folders(tmp_path):
    live_store, starting_store = ArtifactStore(tmp_path), ArtifactStore(tmp_path)  # two processes' stores
    live = live_store.new_staging_dir()
    (live / "00000.nii").write_bytes(b"half an upload")
    dead = tmp_path / "staging" / uuid.uuid4().hex  # a folder whose process died: nobody holds its lock
    dead.mkdir()
    (dead / "00000.nii").write_bytes(b"half an upload")
    others = [tmp_path / "staging" / name for name in ("dicom", "retrieve", "tmpab12cd")]  # owned elsewhere
    for folder in others:
        folder.mkdir()

    assert starting_store.sweep_staging() == 1
    assert not dead.exists()
    assert (live / "00000.nii").read_bytes() == b"half an upload"
    assert all(folder.is_dir() for folder in others)

    live_store.remove_staging(live)
    assert not live.exists()
    assert live_store._staging_locks == {}
    assert starting_store.sweep_staging() == 0


def test_a_removed_folder_releases_its_lock(tmp_path):
    store = ArtifactStore(tmp_path)
    opened = len(os.listdir("/proc/self/fd"))
    for _ in range(5):
        store.remove_staging(store.new_staging_dir())
    assert len(os.listdir("/proc/self/fd")) == opened
