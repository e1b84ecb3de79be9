"""kbr.io: the one file lock (with the no-locks fallback) and atomic writes with unique temporary names."""
import errno
import logging

import pytest

from kbr.io import atomic_output, file_lock, temporary_path


def test_lock_without_file_system_locks_warns_and_goes_on(tmp_path, monkeypatch, caplog):
    import filelock

    def no_locks(self, *a, **k):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(filelock.FileLock, "acquire", no_locks)
    with caplog.at_level(logging.WARNING, logger="kbr.io"):
        with file_lock(tmp_path / "table") as lock:
            (tmp_path / "table").write_text("written")
    assert (tmp_path / "table").read_text() == "written" and lock == tmp_path / "table.lock"
    assert "no file locks" in caplog.text and str(tmp_path) in caplog.text


def test_lock_other_errors_raise(tmp_path, monkeypatch):
    import filelock

    monkeypatch.setattr(filelock.FileLock, "acquire", lambda self, *a, **k: (_ for _ in ()).throw(OSError(errno.EIO, "I/O")))
    with pytest.raises(OSError, match="I/O"):
        with file_lock(tmp_path / "x"):
            pass


def test_lock_is_exclusive_and_times_out_naming_the_file(tmp_path):
    with file_lock(tmp_path / "shared"):
        with pytest.raises(TimeoutError, match=r"shared\.lock.*0\.2 s"):
            with file_lock(tmp_path / "shared", timeout=0.2):
                pass
    with file_lock(tmp_path / "shared", timeout=0.2):   # released: free again
        pass


def test_atomic_output_keeps_the_suffix_when_asked_and_cleans_up(tmp_path):
    a, b = temporary_path(tmp_path / "d.png", keep_suffix=True), temporary_path(tmp_path / "d.png", keep_suffix=True)
    assert a != b and a.suffix == ".png" and a.name.startswith(".d.png.")
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "d.png", keep_suffix=True) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    with atomic_output(tmp_path / "d.png", keep_suffix=True) as tmp:
        tmp.write_bytes(b"full")
    assert [p.name for p in tmp_path.iterdir()] == ["d.png"] and (tmp_path / "d.png").read_bytes() == b"full"


def test_torch_threads_follow_the_slurm_allocation(monkeypatch):
    import torch

    from kbr.io import use_allocated_cpus

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        monkeypatch.setenv("SLURM_CPUS_PER_TASK", "1")
        assert use_allocated_cpus() == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("SLURM_CPUS_PER_TASK", "64")      # never more than the affinity allows
        torch.set_num_threads(1)
        assert use_allocated_cpus() == 1
    finally:
        torch.set_num_threads(before)
