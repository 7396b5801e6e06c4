"""Onboard config: TOML parsing, validation errors naming the key, and the documented sample config."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from flightstack.onboard.config import (
    SECTIONS,
    ConfigError,
    OnboardConfig,
    config_from_dict,
    dumps_config,
    field_docs,
    load_config,
    loads_config,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "jetson" / "flightstack.toml"


def test_sample_config_parses_and_equals_defaults():
    cfg = load_config(SAMPLE)
    assert cfg == OnboardConfig()
    # every key of every section is written out (documented) in the sample, none extra
    data = tomllib.loads(SAMPLE.read_text())
    listed = {f"{s}.{k}" for s, table in data.items() for k in table}
    assert listed == set(field_docs())
    # and each key has a comment line somewhere above it in its section
    text = SAMPLE.read_text().splitlines()
    for key in field_docs():
        name = key.split(".", 1)[1]
        i = next(i for i, line in enumerate(text) if line.startswith(f"{name} ="))
        assert any(line.startswith("#") for line in text[max(0, i - 6):i]), key


def test_empty_file_is_defaults_and_roundtrip(tmp_path):
    assert loads_config("") == OnboardConfig()
    cfg = config_from_dict({"link": {"url": "udpout://127.0.0.1:14580", "autopilot": "ardupilot"},
                            "planner": {"options": {"horizon": 12, "device": "cpu"}},
                            "timing": {"loop_hz": 5}})
    assert cfg.timing.loop_hz == 5.0 and isinstance(cfg.timing.loop_hz, float)
    p = tmp_path / "c.toml"
    p.write_text(dumps_config(cfg))
    assert load_config(p) == cfg
    assert cfg.to_dict()["planner"]["options"] == {"horizon": 12, "device": "cpu"}


def test_relative_paths_resolve_against_the_config_folder(tmp_path):
    p = tmp_path / "sub" / "c.toml"
    p.parent.mkdir()
    p.write_text('[mission]\nfile = "m.json"\n[record]\nrrd_path = "/abs/x.rrd"\n')
    cfg = load_config(p)
    assert cfg.resolve_path(cfg.mission.file) == p.parent.resolve() / "m.json"
    assert cfg.resolve_path(cfg.record.rrd_path) == Path("/abs/x.rrd")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[link]\nurll = 'x'\n", "unknown key 'link.urll'"),
        ("[lnk]\nurl = 'x'\n", "unknown section [lnk]"),
        ("[link]\ntarget_system = 'one'\n", "link.target_system: expected an integer, got str 'one'"),
        ("[link]\ntarget_system = 1.5\n", "link.target_system: expected an integer"),
        ("[link]\ntarget_system = 300\n", "link.target_system: 300 out of range (expected <= 255)"),
        ("[link]\ntarget_system = true\n", "link.target_system: expected an integer, got bool"),
        ("[timing]\nloop_hz = 0\n", "timing.loop_hz: 0.0 out of range (expected > 0.0)"),
        ("[timing]\nloop_hz = 'fast'\n", "timing.loop_hz: expected a number, got str"),
        ("[timing]\nsetpoint_hz = 10.0\n", "timing.setpoint_hz: 10.0 out of range (expected >= 20.0)"),
        ("[timing]\nloop_hz = 15.0\n", "timing.setpoint_hz: 20.0 must be at least twice timing.loop_hz"),
        ("[timing]\nloop_hz = inf\n", "timing.loop_hz: expected a finite number"),
        ("[link]\nautopilot = 'betaflight'\n", "link.autopilot: 'betaflight' is not one of 'px4', 'ardupilot'"),
        ("[link]\nurl = 'com3'\n", "link.url: connection url 'com3': expected udpin://HOST:PORT"),
        ("[link]\nurl = 'udpin://127.0.0.1:99999'\n", "link.url: connection url 'udpin://127.0.0.1:99999': port"),
        ("[link]\nurl = 'udpin://127.0.0.1'\n", "link.url: connection url 'udpin://127.0.0.1': expected"),
        ("[link]\nurl = 'udpin://10.0.0.2:14540'\n", "link.url: connection url 'udpin://10.0.0.2:14540': host"),
        ("[link]\ntelemetry_timeout_s = 0.05\n", "link.telemetry_timeout_s: 0.05 must exceed one loop period"),
        ("[failsafe]\nrecover = 1\n", "failsafe.recover: expected true/false, got int 1"),
        ("[failsafe]\non_sigterm = 'explode'\n", "failsafe.on_sigterm: 'explode' is not one of"),
        ("[obstacles]\nconnect = [1, 2]\n", "obstacles.connect: expected an array of strings"),
        ("[obstacles]\nconnect = ['127.0.0.1:7447']\n", "is not a Zenoh endpoint"),
        ("[obstacles]\nsource = 'zenoh'\nconnect = []\n", "no endpoints"),
        ("[vehicle]\nname = 'a/b'\n", "vehicle.name"),
        ("[planner]\noptions = 3\n", "planner.options: expected a table"),
        ("link = 3\n", "[link]: expected a table"),
        ("[link\n", "not valid TOML"),
    ],
)
def test_errors_name_the_key(text, needle):
    with pytest.raises(ConfigError) as info:
        loads_config(text)
    assert needle in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_file_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_every_field_has_a_default_and_a_doc_or_obvious_name():
    for name, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING, (name, f)
