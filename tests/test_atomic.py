"""omnisat_train.atomic: old content or new, never a prefix; temp files cleaned or findable; default permissions."""

import json
import os
import stat
import subprocess
import sys

import pytest

from omnisat_train.atomic import (
    atomic_directory,
    atomic_file,
    atomic_write_json,
    atomic_write_text,
    stale_temp_files,
)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def default_mode(bits: int) -> int:
    umask = os.umask(0)
    os.umask(umask)
    return bits & ~umask


def test_a_failed_write_keeps_the_old_content_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "a.json"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError, match="mid-write"), atomic_file(path) as f:
        f.write(b"half of the new")
        raise RuntimeError("mid-write")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_json_bytes_and_permissions(tmp_path):
    path = atomic_write_json(tmp_path / "sub" / "m.json", {"b": 1, "a": [1, 2]})
    assert path.read_bytes() == b'{\n "a": [\n  1,\n  2\n ],\n "b": 1\n}\n'  # indent 1, sorted keys, newline
    atomic_write_json(path, {"b": 1, "a": 2}, indent=2, sort_keys=False)
    assert path.read_text() == json.dumps({"b": 1, "a": 2}, indent=2) + "\n"
    # Created with the process's default permissions, not mkstemp's 0600 / mkdtemp's 0700: shared data stays
    # readable by the group that shares it.
    assert mode(path) == default_mode(0o666)
    with atomic_directory(tmp_path / "d") as tmp:
        (tmp / "x").write_text("x")
    assert mode(tmp_path / "d") == default_mode(0o777)


def test_a_killed_writer_leaves_a_temp_file_that_stale_temp_files_finds(tmp_path):
    path = tmp_path / "shard-000000.tar"
    code = (
        "import os, signal, sys\n"
        "from omnisat_train.atomic import atomic_file\n"
        "with atomic_file(sys.argv[1]) as f:\n"
        "    f.write(b'half a tar'); f.flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(path)])
    assert proc.returncode == -9
    assert not path.exists()
    (stale,) = stale_temp_files(path)
    assert stale.read_bytes() == b"half a tar" and stale.name.startswith(".shard-000000.tar.")
    assert stale_temp_files(tmp_path / "shard-000001.tar") == []  # another target's temp files are not its
