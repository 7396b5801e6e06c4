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
    deployed_config,
    dumps_config,
    field_docs,
    load_config,
    loads_config,
)
from flightstack.onboard.config_file import documented_toml

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "jetson" / "flightstack.toml"


def test_deployed_config_file_is_the_generated_text_and_parses_to_the_deployed_config():
    assert SAMPLE.read_text(encoding="utf-8") == documented_toml(), (
        "deploy/jetson/flightstack.toml is stale: python -m flightstack.onboard.config_file --write " + str(SAMPLE))
    cfg = load_config(SAMPLE)
    assert cfg == deployed_config()
    # the deployed planner budget is the one SITL flies (not the planner's built-in 0.08 s)
    assert cfg.planner.name == "scale_admm" and cfg.planner.options == {"budget_s": 0.06}
    assert dataclasses.replace(cfg, planner=OnboardConfig().planner) == OnboardConfig()
    # every key of every section is written out (documented) in the sample, none extra
    data = tomllib.loads(SAMPLE.read_text())
    listed = {f"{s}.{k}" for s, table in data.items() for k in table}
    assert listed == set(field_docs())
    # and each key is preceded by its comment: doc line, then [unit; range; default]
    text = SAMPLE.read_text().splitlines()
    for key, doc in field_docs().items():
        assert doc, f"{key}: no doc line"
        name = key.split(".", 1)[1]
        i = next(i for i, line in enumerate(text) if line.startswith(f"{name} ="))
        assert text[i - 1].startswith("#") and "default " in " ".join(text[i - 3:i]), key


def test_every_dimensioned_field_has_its_unit():
    """A key named for a quantity (_s, _m, _mps, _hz) declares that unit, so the documented file states it."""
    from flightstack.params import param_table

    expected = {"_s": "s", "_m": "m", "_mps": "m/s", "_hz": "Hz", "_s2": "s^2"}
    for section, cls in SECTIONS.items():
        for row in param_table(cls):
            suffix = next((x for x in ("_mps", "_hz", "_s2", "_s", "_m") if row["name"].endswith(x)), None)
            if suffix is not None:
                assert row["unit"] == expected[suffix], f"{section}.{row['name']}: unit {row['unit']!r}"


def test_config_file_tool_checks_and_writes(tmp_path, capsys):
    from flightstack.onboard.config_file import main

    p = tmp_path / "flightstack.toml"
    assert main(["--write", str(p)]) == 0 and load_config(p) == deployed_config()
    assert main(["--check", str(p)]) == 0
    p.write_text(p.read_text().replace("sigterm_hold_s = 1.0", "sigterm_hold_s = 2.0"))
    assert main(["--check", str(p)]) == 1
    assert "differs" in capsys.readouterr().err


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


def test_link_timeout_default_outlasts_px4_heartbeat_gaps():
    """PX4 beats at 1 Hz; under CPU steal the gaps reached 2.3 s (tools/results/px4_sitl/behaviour.md), and 1.5 s
    gave "link lost before takeoff" in 2 of 7 real PX4 flights: the default must outlast them (3 s, as
    QGroundControl and MAVSDK), while the telemetry timeout stays short."""
    cfg = OnboardConfig()
    assert cfg.link.link_timeout_s >= 3.0 > 2.3
    assert cfg.link.telemetry_timeout_s == 0.5
