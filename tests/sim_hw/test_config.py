"""Simulator configs: shipped files load, bad values are rejected with the dotted key named."""

from __future__ import annotations

import pytest

from conftree import ConfigError
from sim_hw import config_names, load_sim_config


def test_shipped_configs_load_with_the_documented_geometry():
    assert {"small", "magaox", "elt_toy"} <= set(config_names())
    small, magaox = load_sim_config("small"), load_sim_config("magaox")
    assert (small.wfs.pupil_box_px, small.dm.n_act, small.wfs.n_steps) == (24, 14, 20)
    assert (magaox.wfs.pupil_box_px, magaox.dm.n_act, magaox.modes.n_modes) == (64, 50, 1563)
    assert magaox.dm.crosstalk == 0.15 and magaox.wfs.fft_size == 360
    assert load_sim_config("elt_toy").telescope.pupil == "elt_toy"


@pytest.mark.parametrize(("override", "key"), [
    ({"wfs": {"padding_q": 2.0}}, "wfs.padding_q"),
    ({"wfs": {"pupil_box_px": 4}}, "wfs.pupil_box_px"),
    ({"wfs": {"pupil_margin_px": 11}}, "wfs.pupil_margin_px"),
    ({"wfs": {"pupil_margin_px": -1}}, "wfs.pupil_margin_px"),
    ({"atmosphere": {"cn2_fractions": [0.5, 0.5]}}, "atmosphere.cn2_fractions"),
    ({"atmosphere": {"r0_m": 0.0}}, "atmosphere.r0_m"),
    ({"atmosphere": {"screen_px": 1000}}, "atmosphere.screen_px"),
    ({"timing": {"loop_delay_frames": 1.25}}, "timing.loop_delay_frames"),
    ({"camera": {"model": "ccd"}}, "camera.model"),
    ({"dm": {"crosstalk": 1.5}}, "dm.crosstalk"),
    ({"photons": {"magnitude": "bright"}}, "photons.magnitude"),
    ({"wfs": {"padding": 3.0}}, "wfs.padding"),
    ({"modes": {"kind": "petals+fourier"}}, "modes.kind"),
])
def test_bad_values_are_rejected_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_sim_config("small", override)


def test_low_padding_needs_an_explicit_opt_in():
    cfg = load_sim_config("small", {"wfs": {"padding_q": 2.5, "allow_low_padding": True}})
    assert cfg.wfs.fft_size == 100


def test_unknown_config_name_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError, match="small"):
        load_sim_config("nonesuch")
    p = tmp_path / "mine.toml"
    p.write_text('name = "mine"\n[dm]\nn_act = 12\n')
    assert load_sim_config(p).dm.n_act == 12


def test_an_empty_config_is_a_bench_that_builds(tmp_path):
    from sim_hw import build_bench

    path = tmp_path / "empty.toml"
    path.write_text("")
    cfg = load_sim_config(path)
    bench = build_bench(cfg)
    assert bench.modes.n_modes == cfg.modes.n_modes == 140
    assert bench.modes.basis_id == "custom-fourier-140-v1"


def test_pupil_margin_sets_the_pupil_size_inside_its_box():
    from sim_hw import build_bench

    assert load_sim_config("small").wfs.n_pupil == (24 - 4) * 2     # the default margin: 2 px
    cfg = load_sim_config("small", {"wfs": {"pupil_margin_px": 4}})
    assert cfg.wfs.n_pupil == (24 - 8) * 2
    mask = build_bench(cfg).valid_pixel_mask()
    rows, cols = (mask[:24, :24].any(axis=1).nonzero()[0], mask[:24, :24].any(axis=0).nonzero()[0])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (4, 19, 4, 19)   # centred: 4 dark px each side
