"""The one atomic writer (calib.io)."""

import os

import pytest

from calib.io import atomic_write_text


def test_atomic_write_new_and_replace(tmp_path):
    target = tmp_path / "sub" / "result.json"
    atomic_write_text(target, "first\n")
    assert target.read_text() == "first\n"
    atomic_write_text(target, "second \u00e9\n")
    assert target.read_text(encoding="utf-8") == "second \u00e9\n"
    assert os.listdir(target.parent) == ["result.json"]


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_atomic_write_failure_keeps_original(tmp_path, monkeypatch, exc):
    target = tmp_path / "result.json"
    target.write_text("original\n")
    seen = []

    def failing_replace(src, dst):
        seen.append((str(src), str(dst)))
        assert os.path.exists(src)  # the temporary file was written
        assert open(src).read() == "new\n"
        raise exc

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(type(exc)) as info:
        atomic_write_text(target, "new\n")
    assert seen and seen[0][1] == str(target)
    assert os.path.dirname(seen[0][0]) == str(tmp_path)  # same folder: rename is atomic
    assert target.read_text() == "original\n"
    assert os.listdir(tmp_path) == ["result.json"]
    if isinstance(exc, OSError):
        assert info.value.filename == str(target)  # messages name the target, not the temporary file


def test_atomic_write_failure_while_writing(tmp_path):
    target = tmp_path / "result.json"
    target.write_text("original\n")
    with pytest.raises(TypeError):
        atomic_write_text(target, 12345)  # not text: fails inside the write
    assert target.read_text() == "original\n"
    assert os.listdir(tmp_path) == ["result.json"]


def test_atomic_write_file_mode(tmp_path):
    """Not mkstemp's 0600: a new file gets 0666 minus the umask, a replaced one keeps its mode."""
    umask = os.umask(0o022)
    os.umask(umask)
    new = tmp_path / "new.json"
    atomic_write_text(new, "x")
    assert new.stat().st_mode & 0o777 == 0o666 & ~umask
    old = tmp_path / "old.json"
    old.write_text("x")
    os.chmod(old, 0o640)
    atomic_write_text(old, "y")
    assert old.stat().st_mode & 0o777 == 0o640 and old.read_text() == "y"
