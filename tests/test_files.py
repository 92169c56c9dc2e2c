"""datagen.bop.files: atomic writes, the whole file or nothing (docs/design.md, "Dataset layout": a temporary name,
then a rename; no run writes through a link)."""
import errno
import os
import stat
import threading

import pytest

from datagen.bop import files
from datagen.bop.files import atomic_write_bytes, atomic_write_text


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


@pytest.mark.parametrize("unique", [False, True])
def test_writes_the_bytes_creating_parents_and_replacing_an_old_file(tmp_path, unique):
    p = tmp_path / "a" / "b" / "f.bin"
    atomic_write_bytes(p, b"first\x00\xff", unique=unique)
    assert p.read_bytes() == b"first\x00\xff"
    atomic_write_bytes(p, b"2", unique=unique)
    assert p.read_bytes() == b"2"
    assert _leftovers(p.parent) == []


def test_text_is_utf8(tmp_path):
    text = "K \u00fc \u20ac \U0001f600\n"
    atomic_write_text(tmp_path / "t.txt", text)
    assert (tmp_path / "t.txt").read_bytes() == text.encode("utf-8")


class _FullDisk:
    """A file object whose write fails half way like a full disk (some bytes reach the file first)."""

    def __init__(self, real):
        self.real = real

    def write(self, data):
        self.real.write(data[: len(data) // 2])
        self.real.flush()
        raise OSError(errno.ENOSPC, "No space left on device")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.real.close()
        return False


@pytest.mark.parametrize("unique", [False, True])
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch, unique):
    p = tmp_path / "data.json"
    p.write_bytes(b"old contents")
    real_fdopen = os.fdopen
    monkeypatch.setattr(files.os, "fdopen", lambda fd, *a, **kw: _FullDisk(real_fdopen(fd, *a, **kw)))
    with pytest.raises(OSError) as e:
        atomic_write_bytes(p, b"new contents that do not fit" * 100, unique=unique)
    assert e.value.errno == errno.ENOSPC
    assert p.read_bytes() == b"old contents"
    assert _leftovers(tmp_path) == []
    # a first write that fails leaves no file at all
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "fresh.bin", b"x" * 10, unique=unique)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["data.json"]


def test_a_failed_rename_or_an_interrupt_leaves_no_temporary(tmp_path, monkeypatch):
    p = tmp_path / "f"
    p.write_bytes(b"old")

    def boom(*a, **kw):
        raise KeyboardInterrupt
    monkeypatch.setattr(files.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"old" and _leftovers(tmp_path) == []


def test_a_link_at_the_destination_is_replaced_and_its_target_untouched(tmp_path):
    target = tmp_path / "target.txt"
    target.write_text("the user's file")
    link = tmp_path / "out.txt"
    link.symlink_to(target)
    atomic_write_text(link, "ours")
    assert not link.is_symlink() and link.read_text() == "ours"
    assert target.read_text() == "the user's file"


def test_a_stale_temporary_or_a_link_at_the_temporary_name_is_not_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    p = tmp_path / "f.json"
    (tmp_path / "f.json.tmp").symlink_to(victim)
    atomic_write_text(p, "{}")
    assert p.read_text() == "{}" and victim.read_text() == "keep me"
    assert _leftovers(tmp_path) == []
    (tmp_path / "f.json.tmp").write_text("a stale half-written file of a killed run")
    atomic_write_text(p, "[1]")
    assert p.read_text() == "[1]" and _leftovers(tmp_path) == []


def test_file_modes(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_bytes(tmp_path / "plain", b"x")
        atomic_write_bytes(tmp_path / "uniq", b"x", unique=True)
    finally:
        os.umask(old)
    # the plain write gets open()'s mode under the umask; the unique one (mkstemp makes 0600) is made 0644
    assert stat.S_IMODE((tmp_path / "plain").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "uniq").stat().st_mode) == 0o644


def test_concurrent_unique_writers_never_clash_and_the_result_is_one_whole_file(tmp_path):
    p = tmp_path / "mesh.ply"
    n_threads, n_writes, size = 6, 15, 64 * 1024
    payloads = [bytes([65 + i]) * size for i in range(n_threads)]
    errors = []
    barrier = threading.Barrier(n_threads)

    def writer(i):
        barrier.wait()
        for _ in range(n_writes):
            try:
                atomic_write_bytes(p, payloads[i], unique=True)
            except Exception as exc:  # noqa: BLE001 - collected for the assertion
                errors.append(exc)
            data = p.read_bytes()
            if data not in payloads:
                errors.append(ValueError(f"a reader saw a mixed or partial file ({len(data)} bytes)"))

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert p.read_bytes() in payloads
    assert _leftovers(tmp_path) == []
