import os
import threading

import pytest

from torchdrift._io import atomic_write, atomic_write_csv, atomic_write_text


def test_atomic_write_keeps_the_old_file_on_failure_and_leaves_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "out.txt", "old")

    def half_then_fail(fh):
        fh.write(b"new but incomplete")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_atomic_write_applies_the_umask_without_changing_it(tmp_path):
    previous = os.umask(0o027)
    try:
        path = atomic_write_text(tmp_path / "mode.txt", "x")
        assert os.umask(0o027) == 0o027                  # still ours
    finally:
        os.umask(previous)
    assert path.stat().st_mode & 0o777 == 0o640


def test_concurrent_writers_each_leave_a_complete_file(tmp_path):
    def write(i):
        atomic_write_csv(tmp_path / f"t{i % 3}.csv", [{"a": i, "b": "x" * 10_000}], ("a", "b"))

    threads = [threading.Thread(target=write, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(3):
        lines = (tmp_path / f"t{i}.csv").read_text().splitlines()
        assert lines[0] == "a,b" and len(lines) == 2 and lines[1].endswith("x" * 10_000)
    assert not list(tmp_path.glob(".*.tmp"))
