"""``rtc streams`` subcommands."""

from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np
from streams import Stream, cli

from ._procs import dying_writer_body


def test_list_shows_streamctrl_columns(reference, capsys):
    assert cli.main(["list", "--interval", "0"]) == 0
    out = capsys.readouterr().out
    assert "inode" in out and "cnt0" in out and "creaPID" in out and "#sem" in out
    assert "golden_wfs" in out and "4x64x64" in out and "stale" in out
    assert cli.main(["list", "--interval", "0", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["golden_cam"]["cnt0"] == 6 and rows["golden_cam"]["shape"] == [17, 33]


def test_list_reports_a_bad_file_without_failing(reference, capsys):
    (reference / "junk.im.shm").write_bytes(b"\0" * 100)
    assert cli.main(["list", "--interval", "0"]) == 0
    assert "junk" in capsys.readouterr().out


def test_show_json_has_the_contract_fields(reference, capsys):
    assert cli.main(["show", "golden_wfs", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["name"] == "golden_wfs" and d["shape"] == [4, 64, 64] and d["dtype"] == "float32"
    assert (d["cnt0"], d["cnt1"], d["cbsize"]) == (7, 0, 0)
    assert d["keywords"] == {"NFRAMES": 7, "GAIN": 0.375, "MODEL": "unet-f16", "NEG": -42}
    assert cli.main(["show", "golden_modes"]) == 0
    assert "NMODES" in capsys.readouterr().out


def test_save_writes_the_current_frame(reference, tmp_path, capsys):
    path = tmp_path / "dm.npy"
    assert cli.main(["save", "golden_dm", str(path)]) == 0
    with Stream.open("golden_dm") as s:
        np.testing.assert_array_equal(np.load(path), s.array)


def test_monitor_prints_shmimmon_lines(shm, name, capsys):
    with Stream.create(name, (2,), np.float32) as s:
        s.write(np.zeros(2))
        assert cli.main(["monitor", name, "--interval", "0.01", "--count", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and all(f"{name}" in ln and "[cnt0          1]" in ln and "Hz]" in ln for ln in lines)


def test_rm_purge_and_errors(shm, name, capsys):
    p = mp.get_context("spawn").Process(target=dying_writer_body, args=(name + "dead", False))
    p.start()
    p.join(30)
    live = Stream.create(name, (2,), np.float32)
    assert cli.main(["purge", "--dry-run"]) == 0
    assert (shm / f"{name}dead.im.shm").exists() and "would remove" in capsys.readouterr().out
    assert cli.main(["purge"]) == 0
    assert not (shm / f"{name}dead.im.shm").exists() and (shm / f"{name}.im.shm").exists()
    assert cli.main(["rm", name]) == 0 and not (shm / f"{name}.im.shm").exists()
    live.close()
    assert cli.main(["rm", name]) == 1
    assert cli.main(["show", "nosuch"]) == 1 and "not found" in capsys.readouterr().err
    assert cli.main([]) == 2
    assert cli.main(["--help"]) == 0
