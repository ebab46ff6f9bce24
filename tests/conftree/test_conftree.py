"""conftree: unknown keys, wrong types and out-of-range values are errors that name the dotted key."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from conftree import (
    ConfigError,
    bounds,
    choices,
    from_dict,
    load,
    replace_path,
    to_dict,
)


@dataclass(frozen=True)
class Inner:
    gain: float = field(default=0.3, metadata=bounds(0.0, 1.5))
    clock: str = field(default="lockstep", metadata=choices("lockstep", "realtime"))
    shape: tuple[int, int] = (4, 4)


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner = field(default_factory=Inner)
    rates: tuple[float, ...] = field(default=(1000.0,), metadata=bounds(0.0, lo_open=True))
    enabled: bool = True


def test_defaults_fill_missing_keys():
    cfg = from_dict(Outer, {"name": "a"})
    assert cfg.inner.gain == 0.3 and cfg.rates == (1000.0,) and cfg.enabled is True


def test_unknown_key_is_named_with_its_path():
    with pytest.raises(ConfigError, match=r"inner\.gian: unknown key"):
        from_dict(Outer, {"name": "a", "inner": {"gian": 0.1}})


def test_out_of_range_value_is_named():
    with pytest.raises(ConfigError, match=r"inner\.gain: must be <= 1.5, got 3.0"):
        from_dict(Outer, {"name": "a", "inner": {"gain": 3.0}})


def test_bad_choice_and_bad_type_are_named():
    with pytest.raises(ConfigError, match=r"inner\.clock: must be one of"):
        from_dict(Outer, {"name": "a", "inner": {"clock": "fast"}})
    with pytest.raises(ConfigError, match=r"enabled: expected true or false"):
        from_dict(Outer, {"name": "a", "enabled": 1})
    with pytest.raises(ConfigError, match=r"inner\.shape: expected 2 values"):
        from_dict(Outer, {"name": "a", "inner": {"shape": [1, 2, 3]}})
    with pytest.raises(ConfigError, match=r"rates\[1\]: must be > 0.0"):
        from_dict(Outer, {"name": "a", "rates": [1.0, 0.0]})


def test_missing_required_key():
    with pytest.raises(ConfigError, match=r"name: required key missing"):
        from_dict(Outer, {})


def test_load_reads_toml_and_names_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('name = "x"\n[inner]\ngain = 0.5\n')
    cfg = load(Outer, path)
    assert cfg.inner.gain == 0.5
    path.write_text('name = "x"\n[inner]\ngain = "high"\n')
    with pytest.raises(ConfigError, match=r"c\.toml: inner\.gain: expected a number"):
        load(Outer, path)
    path.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(Outer, path)


def test_round_trip_and_replace_path():
    cfg = from_dict(Outer, {"name": "a", "rates": [2000.0]})
    assert from_dict(Outer, to_dict(cfg)) == cfg
    new = replace_path(cfg, "inner.gain", 0.7)
    assert new.inner.gain == 0.7 and cfg.inner.gain == 0.3
    with pytest.raises(ConfigError, match="must be <= 1.5"):
        replace_path(cfg, "inner.gain", 9.0)
    with pytest.raises(ConfigError, match="unknown key"):
        replace_path(cfg, "inner.nope", 1)


def test_command_line_overrides_parse_as_toml_values():
    from conftree import parse_overrides

    assert parse_overrides(["inner.gain=0.5", "name=aol1", "rates=[1.0, 2.0]", "enabled=false"]) == {
        "inner": {"gain": 0.5}, "name": "aol1", "rates": [1.0, 2.0], "enabled": False}
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_overrides(["gain"])
    with pytest.raises(ConfigError, match="both as a value and as a table"):
        parse_overrides(["a=1", "a.b=2"])
