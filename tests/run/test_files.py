"""The shared file helpers: an output that exists is kept unless forced, an output is written
whole or not at all (``apex_pong.run.outputs``), and a small file the user names is read only
when it is a regular, readable, small UTF-8 file (``apex_pong.config.reading``)."""

from __future__ import annotations

import os
import re
import threading

import pytest

from apex_pong.config.reading import read_small_text
from apex_pong.run.outputs import atomic_output, check_writable_output

# ------------------------------------------------------------------------------ outputs


def test_a_new_output_passes_and_an_existing_one_needs_force(tmp_path):
    new = tmp_path / "a.png"
    assert check_writable_output(new, False, "--out") == new
    new.write_bytes(b"old")
    with pytest.raises(ValueError, match=r"^--out='.*a\.png' already exists; pass --force to replace it$"):
        check_writable_output(new, False, "--out")
    assert check_writable_output(new, True, "--out") == new
    assert new.read_bytes() == b"old"  # a check writes nothing


def test_an_output_that_is_a_folder_a_device_or_below_a_file_is_refused_even_with_force(tmp_path):
    (tmp_path / "dir").mkdir()
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    (tmp_path / "file").write_text("x")
    cases = [
        (tmp_path / "dir", "is a folder"),
        (fifo, "is not a regular file"),
        ("/dev/null", "is not a regular file"),
        (tmp_path / "file" / "below.png", "is a file, not a folder"),
    ]
    for path, match in cases:
        for force in (False, True):
            with pytest.raises(ValueError, match=match):
                check_writable_output(path, force, "--video")


def test_a_broken_link_counts_as_an_existing_output(tmp_path):
    link = tmp_path / "link.gif"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="already exists"):
        check_writable_output(link, False, "--video")


def test_atomic_output_renames_a_whole_file_and_removes_it_on_failure(tmp_path):
    out = tmp_path / "sub" / "f.gif"
    with atomic_output(out) as tmp:
        assert tmp.parent == out.parent and tmp.suffix == ".gif" and tmp != out
        tmp.write_bytes(b"whole")
        assert not out.exists()  # nothing under the final name while it is written
    assert out.read_bytes() == b"whole"
    assert sorted(p.name for p in out.parent.iterdir()) == ["f.gif"]
    with pytest.raises(RuntimeError), atomic_output(out, force=True) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("the writer died")
    assert out.read_bytes() == b"whole"
    assert sorted(p.name for p in out.parent.iterdir()) == ["f.gif"]
    with atomic_output(out, force=True) as tmp:
        tmp.write_bytes(b"new")
    assert out.read_bytes() == b"new"


def test_atomic_output_without_force_keeps_a_file_that_appeared_meanwhile(tmp_path):
    out = tmp_path / "f.png"
    with (
        pytest.raises(ValueError, match="appeared while it was written"),
        atomic_output(out, force=False, flag_name="--out") as tmp,
    ):
        tmp.write_bytes(b"mine")
        out.write_bytes(b"someone else's")
    assert out.read_bytes() == b"someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]


# ------------------------------------------------------------------------------ inputs


def test_a_small_utf8_file_is_read(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("lr = 1e-3  # é\n", encoding="utf-8")
    assert read_small_text(path, "config file") == "lr = 1e-3  # é\n"


def _bytes(path, data):
    path.write_bytes(data)
    return path


def _sparse(path, size):
    """A file of ``size`` bytes that takes no disk (a hole)."""
    with open(path, "wb") as fh:
        fh.truncate(size)
    return path


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p, "does not exist"),
        (lambda p: p.mkdir() or p, "is a folder"),
        (lambda p: os.mkfifo(p) or p, "is a FIFO"),
        (lambda p: "/dev/zero", "is a character device"),
        (lambda p: "/dev/urandom", "is a character device"),
        (lambda p: p.symlink_to("/dev/zero") or p, "is a character device"),
        (lambda p: _bytes(p, b"lr = 1\n\xff\xfe\n"), r"is not UTF-8 text \(byte 0xff at offset 7\)"),
        (lambda p: _sparse(p, 5 << 30), "is 5368709120 bytes; allowed: at most"),
        (lambda p: "/proc/self/mem", r"cannot be read \(Input/output error\)"),
    ],
    ids=["missing", "folder", "fifo", "dev-zero", "dev-urandom", "link-to-device", "not-utf8", "huge", "eio"],
)
def test_what_is_not_a_small_regular_readable_text_file_is_a_one_line_value_error(tmp_path, make, match):
    path = make(tmp_path / "x.toml")
    result: list[BaseException] = []

    def read():  # a FIFO opened for reading blocks: in a thread, so that a bug cannot hang the test
        try:
            read_small_text(path, "config file")
        except BaseException as exc:  # handed to the test's thread
            result.append(exc)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(10)
    assert not t.is_alive(), f"reading {path} blocked"
    (exc,) = result
    assert isinstance(exc, ValueError), exc
    assert str(exc).startswith(f"config file {str(path)!r} ") and "\n" not in str(exc)
    assert re.search(match, str(exc)), str(exc)


def test_a_file_that_grows_past_the_cap_is_read_no_further(tmp_path):
    """/proc files say 0 bytes and hold more: the cap is on the bytes read, not on st_size."""
    with pytest.raises(ValueError, match=r"is larger than 64 bytes; allowed: at most 64 bytes"):
        read_small_text("/proc/self/maps", "config file", cap=64)


def test_an_unreadable_file_is_named_with_the_reason(tmp_path, monkeypatch):
    path = tmp_path / "c.toml"
    path.write_text("lr = 1\n")

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(os, "open", refuse)
    with pytest.raises(ValueError, match=r"^config file '.*c\.toml' cannot be read \(Permission denied\)$"):
        read_small_text(path, "config file")
