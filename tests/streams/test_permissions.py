"""File mode and group of new streams: ``mode=``/``group=`` and ``$MILK_SHM_MODE``/``$MILK_SHM_GROUP``, and a
stream given to a group is readable by another user of that group (a real second uid, in a subprocess)."""

from __future__ import annotations

import grp
import json
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from streams import Stream, StreamError, StreamValueError

THROWAWAY = 54321  # uid and gid used by no account here (checked below)


def _mode(shm: Path, name: str) -> int:
    return (shm / f"{name}.im.shm").stat().st_mode & 0o7777


def test_mode_from_the_environment_and_the_argument(shm, name, monkeypatch):
    monkeypatch.setenv("MILK_SHM_MODE", "0640")
    Stream.create(name, (2,), np.float32).close()
    Stream.create(name + "a", (2,), np.float32, mode=0o600).close()  # the argument wins
    monkeypatch.setenv("MILK_SHM_MODE", "666")
    Stream.create(name + "b", (2,), np.float32).close()
    monkeypatch.delenv("MILK_SHM_MODE")
    Stream.create(name + "c", (2,), np.float32).close()
    assert [_mode(shm, name + x) for x in ("", "a", "b", "c")] == [0o640, 0o600, 0o666, 0o660]


@pytest.mark.parametrize("env, arg, words", [
    ({"MILK_SHM_MODE": "rw-rw----"}, {}, "MILK_SHM_MODE='rw-rw----' is not an octal"),
    ({"MILK_SHM_MODE": "17777"}, {}, "MILK_SHM_MODE='17777'"),
    ({}, {"mode": 0o10000}, "not a file mode"),
    ({}, {"mode": "0660"}, "not a file mode"),
    ({"MILK_SHM_GROUP": "no-such-group-here"}, {}, "MILK_SHM_GROUP='no-such-group-here': no such group"),
    ({}, {"group": "no-such-group-here"}, "no such group"),
    ({}, {"group": -3}, "not a valid gid"),
    ({}, {"group": 1.5}, "group name or a gid"),
])
def test_bad_mode_or_group_is_refused_before_anything_is_made(shm, name, monkeypatch, env, arg, words):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(StreamValueError, match=words):
        Stream.create(name, (2,), np.float32, **arg)
    assert not list(shm.iterdir())


def test_group_argument_and_environment_set_the_file_group(shm, name, monkeypatch):
    mine = os.getgid()
    Stream.create(name, (2,), np.float32, group=mine).close()
    monkeypatch.setenv("MILK_SHM_GROUP", grp.getgrgid(mine).gr_name)
    Stream.create(name + "e", (2,), np.float32).close()
    assert (shm / f"{name}.im.shm").stat().st_gid == (shm / f"{name}e.im.shm").stat().st_gid == mine


@pytest.mark.skipif(os.geteuid() == 0, reason="root may give a file to any group")
def test_group_this_user_is_not_in_is_a_clear_error(shm, name):
    other = next(g.gr_gid for g in grp.getgrall() if g.gr_gid not in os.getgroups())
    with pytest.raises(StreamError, match="cannot give"):
        Stream.create(name, (2,), np.float32, group=other)
    assert not list(shm.iterdir())


CHILD = """
    import json, os, sys
    import numpy as np
    from streams import Stream, StreamError, StreamReader   # imported as root, before dropping privileges
    uid, gid = int(sys.argv[1]), int(sys.argv[2])
    os.setgroups([gid])
    os.setgid(gid)
    os.setuid(uid)
    out = {}
    for name in sys.argv[3:]:
        try:
            with StreamReader(name) as r:   # claims a slot: writes semReadPID, needs read-write access
                data, cnt0 = r.stream.snapshot()
                out[name] = ["ok", cnt0, data.tolist(), r.sem_index]
        except StreamError as exc:
            out[name] = ["error", str(exc)]
    print(json.dumps(out))
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to switch to a throwaway uid/gid")
def test_a_user_of_the_group_can_read_a_group_stream_and_others_cannot(name, monkeypatch):
    for lookup in (pwd.getpwuid, grp.getgrgid):
        with pytest.raises(KeyError):
            lookup(THROWAWAY)  # really a throwaway id
    d = Path(tempfile.mkdtemp(prefix="streams_perm_"))
    try:
        os.chown(d, 0, THROWAWAY)
        d.chmod(0o770)  # only root and the group may enter
        monkeypatch.setenv("MILK_SHM_DIR", str(d))
        frame = np.arange(3, dtype=np.float32)
        made = {"grp": dict(mode=0o660, group=THROWAWAY), "owner_only": dict(mode=0o600, group=THROWAWAY),
                "group_ro": dict(mode=0o640, group=THROWAWAY), "root_group": dict(mode=0o660, group=0)}
        streams = {}
        for suffix, kw in made.items():
            s = streams[suffix] = Stream.create(f"{name}{suffix}", (3,), np.float32, **kw)
            s.write(frame)
        assert (d / f"{name}grp.im.shm").stat().st_gid == THROWAWAY
        res = subprocess.run([sys.executable, "-c", textwrap.dedent(CHILD), str(THROWAWAY), str(THROWAWAY),
                              *(f"{name}{x}" for x in made)], capture_output=True, text=True, timeout=60,
                             env=os.environ.copy())
        assert res.returncode == 0, res.stderr
        got = json.loads(res.stdout)
        assert got[f"{name}grp"][:3] == ["ok", 1, frame.tolist()]
        assert int(streams["grp"]._read_pids[got[f"{name}grp"][3]]) == 0  # the child claimed, then released
        for x in ("owner_only", "group_ro", "root_group"):
            assert got[f"{name}{x}"][0] == "error" and "no read-write permission" in got[f"{name}{x}"][1], x
        for s in streams.values():
            s.close()
    finally:
        shutil.rmtree(d)
