"""Tests for worker.imaging.archive: safe extraction and every refusal, with nothing left behind."""

from __future__ import annotations

import io
import random
import re
import stat
import zipfile
from pathlib import Path

import pytest

from worker.imaging.archive import extract_zip
from worker.imaging.errors import ImageValidationError, UploadLimits


def _zip(path: Path, members: dict[str, bytes], *, compression: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression) as handle:
        for name, data in members.items():
            handle.writestr(zipfile.ZipInfo(name), data, compress_type=compression)
    return path


def _refused(zip_path: Path, dest: Path, *, code: str, limits: UploadLimits = UploadLimits()):
    with pytest.raises(ImageValidationError) as caught:
        extract_zip(zip_path, dest=dest, limits=limits)
    assert caught.value.code == code, caught.value.detail
    return caught.value


def _patch(data: bytes, signature: bytes, offset: int, value: bytes) -> bytes:
    """Overwrite ``value`` at ``offset`` into every zip record starting with ``signature``."""
    patched = bytearray(data)
    start = patched.find(signature)
    while start >= 0:
        patched[start + offset : start + offset + len(value)] = value
        start = patched.find(signature, start + 4)
    return bytes(patched)


def test_extracts_files_and_skips_junk(tmp_path):
    archive = _zip(
        tmp_path / "a.zip",
        {
            "study/": b"",
            "study/one.dcm": b"first",
            "study/sub/two.dcm": b"second" * 10,
            "__MACOSX/study/._one.dcm": b"fork",
            "study/.DS_Store": b"finder",
            ".hidden/three.dcm": b"hidden",
        },
    )
    dest = tmp_path / "out"
    members = extract_zip(archive, dest=dest, limits=UploadLimits())
    assert members == [
        (dest / "study" / "one.dcm", "zip member 2"),
        (dest / "study" / "sub" / "two.dcm", "zip member 3"),
    ]
    assert members[1][0].read_bytes() == b"second" * 10
    assert sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*")) == [
        "study",
        "study/one.dcm",
        "study/sub",
        "study/sub/two.dcm",
    ]


@pytest.mark.parametrize(
    "name", ["../evil.dcm", "a/../../evil.dcm", "/etc/evil.dcm", "C:/evil.dcm", "c:evil.dcm", "..\\evil.dcm"]
)
def test_zip_slip_names_refused(tmp_path, name):
    archive = _zip(tmp_path / "slip.zip", {"ok.dcm": b"fine", name: b"evil"})
    dest = tmp_path / "out"
    _refused(archive, dest, code="zip-slip")
    assert not dest.exists() or list(dest.iterdir()) == []
    assert not (tmp_path / "evil.dcm").exists()


def test_symlink_member_refused(tmp_path):
    link = zipfile.ZipInfo("link.dcm")
    link.create_system = 3
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    with zipfile.ZipFile(tmp_path / "link.zip", "w") as handle:
        handle.writestr(link, "/etc/passwd")
    _refused(tmp_path / "link.zip", tmp_path / "out", code="zip-slip")


def test_zip_bomb_refused_by_ratio(tmp_path):
    archive = _zip(tmp_path / "bomb.zip", {"zeros.dcm": bytes(4 * 1024 * 1024)})
    info = zipfile.ZipFile(archive).infolist()[0]
    assert info.file_size / info.compress_size > 200
    _refused(archive, tmp_path / "out", code="zip-bomb")
    assert not (tmp_path / "out" / "zeros.dcm").exists()


def test_lying_size_header_cannot_pass(tmp_path):
    """Declared sizes claim 100 bytes for a 1 MiB member: extraction stops and nothing stays."""
    data = _zip(tmp_path / "honest.zip", {"first.dcm": b"a" * 10, "liar.dcm": bytes(range(256)) * 4096}).read_bytes()
    liar = data.find(b"liar.dcm") - 30  # the second local header
    patched = bytearray(data)
    patched[liar + 22 : liar + 26] = (100).to_bytes(4, "little")
    central = data.rfind(b"PK\x01\x02")  # the second central directory entry
    patched[central + 24 : central + 28] = (100).to_bytes(4, "little")
    (tmp_path / "lying.zip").write_bytes(bytes(patched))
    assert zipfile.ZipFile(tmp_path / "lying.zip").getinfo("liar.dcm").file_size == 100
    dest = tmp_path / "out"
    _refused(tmp_path / "lying.zip", dest, code="corrupt-zip")
    assert list(dest.iterdir()) == []


def test_limits_on_total_size_and_file_count(tmp_path):
    archive = _zip(tmp_path / "many.zip", {f"{k}.dcm": bytes(range(256)) * 4 for k in range(3)})
    _refused(archive, tmp_path / "a", code="too-many-files", limits=UploadLimits(max_files=2))
    _refused(archive, tmp_path / "b", code="too-large", limits=UploadLimits(max_total_bytes=2048))


def test_entry_count_read_from_the_central_directory_before_zipfile(tmp_path, monkeypatch):
    """Directories count; the refusal comes before zipfile builds a ZipInfo per entry."""
    archive = _zip(tmp_path / "dirs.zip", {**{f"d{k}/": b"" for k in range(5)}, "a.dcm": b"x"})
    monkeypatch.setattr(zipfile, "ZipFile", None)  # any use of it would raise TypeError → corrupt-zip
    _refused(archive, tmp_path / "a", code="too-many-files", limits=UploadLimits(max_files=5))
    monkeypatch.undo()
    assert len(extract_zip(archive, dest=tmp_path / "b", limits=UploadLimits(max_files=6))) == 1
    data = archive.read_bytes()
    (tmp_path / "prefixed.zip").write_bytes(b"#!/bin/sh\n" * 10 + data)  # self-extracting style prefix
    assert len(extract_zip(tmp_path / "prefixed.zip", dest=tmp_path / "c", limits=UploadLimits(max_files=6))) == 1
    (tmp_path / "cut.zip").write_bytes(data[: data.rfind(b"PK\x01\x02") + 10] + data[data.rfind(b"PK\x05\x06") :])
    _refused(tmp_path / "cut.zip", tmp_path / "d", code="corrupt-zip")


@pytest.mark.parametrize(
    "name", ["A" * 300 + "/x.dcm", "a/" * 40 + "x.dcm", ("abcdefgh/" * 120) + "x.dcm", "é" * 200 + ".dcm"]
)
def test_long_or_deep_names_refused_before_any_mkdir(tmp_path, name):
    archive = _zip(tmp_path / "long.zip", {"ok/one.dcm": b"fine", name: b"data"})
    dest = tmp_path / "out"
    error = _refused(archive, dest, code="bad-member-name")
    assert "zip member 2" in error.detail and name[:20] not in error.detail
    assert not dest.exists()


def test_messages_name_members_by_position_not_by_name(tmp_path):
    archive = _zip(tmp_path / "n.zip", {"DOE^JOHN/a.dcm": b"x", "DOE^JOHN/inner.zip": b"PK"})
    error = _refused(archive, tmp_path / "out", code="nested-zip")
    assert error.detail == "zip member 2 is itself a zip; nest no archives"


def test_nested_zip_refused_by_name_and_by_content(tmp_path):
    inner = io.BytesIO()
    with zipfile.ZipFile(inner, "w") as handle:
        handle.writestr("x.dcm", b"x")
    by_name = _zip(tmp_path / "n1.zip", {"inner.zip": inner.getvalue()})
    _refused(by_name, tmp_path / "a", code="nested-zip")
    by_content = _zip(tmp_path / "n2.zip", {"sub/first.dcm": b"fine", "sub/inner.dcm": inner.getvalue()})
    _refused(by_content, tmp_path / "b", code="nested-zip")
    assert list((tmp_path / "b").iterdir()) == []  # first.dcm and sub/ were removed again


def test_encrypted_member_refused(tmp_path):
    data = _zip(tmp_path / "plain.zip", {"secret.dcm": b"data"}).read_bytes()
    data = _patch(data, b"PK\x03\x04", 6, b"\x01\x00")  # general-purpose flag bit 0: encrypted
    data = _patch(data, b"PK\x01\x02", 8, b"\x01\x00")
    (tmp_path / "enc.zip").write_bytes(data)
    _refused(tmp_path / "enc.zip", tmp_path / "out", code="encrypted-zip")


def test_corrupt_and_duplicate_archives_refused(tmp_path):
    (tmp_path / "junk.zip").write_bytes(b"this is no zip" * 10)
    _refused(tmp_path / "junk.zip", tmp_path / "a", code="corrupt-zip")
    good = _zip(tmp_path / "good.zip", {"a.dcm": bytes(range(256)) * 64}).read_bytes()
    data = _patch(good, b"PK\x03\x04", 30 + len("a.dcm") + 10, b"\xff" * 8)  # damage the deflate stream
    (tmp_path / "damaged.zip").write_bytes(data)
    _refused(tmp_path / "damaged.zip", tmp_path / "b", code="corrupt-zip")
    with zipfile.ZipFile(tmp_path / "dup.zip", "w") as handle:
        handle.writestr("a.dcm", b"1")
        with pytest.warns(UserWarning, match="Duplicate name"):
            handle.writestr("a.dcm", b"2")
    _refused(tmp_path / "dup.zip", tmp_path / "c", code="corrupt-zip")


def test_refusal_keeps_files_that_were_already_in_dest(tmp_path):
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "keep.txt").write_text("mine")
    archive = _zip(tmp_path / "bad.zip", {"sub/a.dcm": b"fine", "b.dcm": b"PK\x03\x04 nested"})
    _refused(archive, dest, code="nested-zip")
    assert [p.name for p in dest.iterdir()] == ["keep.txt"]


def test_damaged_archives_only_ever_raise_validation_errors_and_leave_nothing(tmp_path):
    members = {f"study/{k}.dcm": bytes(range(256)) * (k + 1) for k in range(4)}
    members["study/sub/x.dcm"] = b"x" * 100
    source = _zip(tmp_path / "source.zip", members).read_bytes()
    rng = random.Random(3)
    for trial in range(400):
        data = bytearray(source)
        if rng.random() < 0.25:
            data = data[: rng.randrange(len(data))]
        else:
            for _ in range(rng.randint(1, 6)):
                data[rng.randrange(len(data))] = rng.randrange(256)
        damaged = tmp_path / f"damaged{trial}.zip"
        damaged.write_bytes(bytes(data))
        dest = tmp_path / f"out{trial}"
        try:
            extract_zip(damaged, dest=dest, limits=UploadLimits())
        except ImageValidationError as error:
            assert re.fullmatch(r"[a-z]+(-[a-z]+)*", error.code) and error.detail
            assert not dest.exists() or list(dest.iterdir()) == []
