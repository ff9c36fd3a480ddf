"""Durable files: atomic replacement and fsynced appends, with faults injected."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from drivers.files import FileStoreError, append_durable, read_text, write_atomic


def test_write_atomic_replaces_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "model.json"
    write_atomic(target, "one")
    write_atomic(target, "two")
    assert target.read_text() == "two"
    assert [p.name for p in tmp_path.iterdir()] == ["model.json"]


def test_failed_rename_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "model.json"
    write_atomic(target, "old")

    def broken_replace(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(FileStoreError, match="cannot write"):
        write_atomic(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["model.json"]


def test_append_durable_writes_header_once(tmp_path: Path) -> None:
    target = tmp_path / "teach.csv"
    append_durable(target, "1,2\n", header="a,b\n")
    append_durable(target, "3,4\n", header="a,b\n")
    assert target.read_text() == "a,b\n1,2\n3,4\n"


def test_append_fsyncs_before_returning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    append_durable(tmp_path / "teach.csv", "x\n")
    assert synced


def test_read_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(FileStoreError, match=r"nope\.csv"):
        read_text(tmp_path / "nope.csv", max_bytes=1024)
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(FileStoreError, match="not UTF-8"):
        read_text(tmp_path / "bin.csv", max_bytes=1024)
