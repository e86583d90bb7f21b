"""Scenario files: shipped ones load, bad fields are refused naming the file and the field."""

import pytest

from sim.errors import ScenarioError
from sim.scenario import (
    Scenario,
    default_scenario_path,
    load_scenario,
    resolve_scenario,
    shipped_scenarios,
)


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_default_scenario_is_shipped_and_loads():
    p = default_scenario_path()
    assert p.is_file() and p.name == "default.toml"
    sc = load_scenario(p)
    assert sc.name == "default" and sc.imu.rate_hz == 200.0
    # Round 2: the opening moved to the door wall's east end and widened to 1.5 m.
    assert sc.world.opening.lo == 4.5 and sc.world.opening.hi == 6.0
    assert sc.world.flight_space is not None
    assert resolve_scenario("default") == p


def test_ships_a_default_and_several_varied_scenarios():
    names = {p.stem for p in shipped_scenarios()}
    assert {"default", "corner", "corridor", "atrium", "window", "dark"} <= names
    loaded = [load_scenario(p) for p in shipped_scenarios()]
    assert {s.name for s in loaded} == names
    assert any(s.world.windows for s in loaded)
    assert any(s.world.fixed_partitions for s in loaded)
    walls = [s.world.materials.wall_albedo for s in loaded]
    assert min(w[1] for w in walls) < 0.3 and max(w[0] for w in walls) > 0.6


@pytest.mark.parametrize("text, field", [
    ("[world]\nfoo = 1\n", "world.foo"),
    ('seed = "many"\n', "seed"),
    ("duration = -1.0\n", "duration"),
    ("[imu]\nrate_hz = 0\n", "imu.rate_hz"),
    ("[path]\nspeed_mps = [1.5, 0.5]\n", "path.speed_mps"),
    ("[person]\nheight_m = [1.7, 3.5]\n", "person.height_m"),
    ('[trajectory]\npattern = "loop"\n', "trajectory.pattern"),
    ('[world.materials]\nwall_textures = ["marble"]\n', "world.materials.wall_textures"),
    ("[world.lights]\ncamera_grid = [2, -1]\n", "world.lights.camera_grid.1"),
])
def test_bad_field_names_the_file_and_the_field(tmp_path, text, field):
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert str(p) in msg and f"field '{field}'" in msg, msg


def test_inconsistent_geometry_is_refused_naming_the_section(tmp_path):
    p = _write(tmp_path, "[world]\nopening = { lo = 8.0, hi = 9.0, height = 2.0 }\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert str(p) in msg and "field 'world'" in msg and "opening" in msg, msg
    p = _write(tmp_path, "[world]\nhidden_space = { lo = [-1, 8, 0], hi = [6, 11, 3] }\n")
    with pytest.raises(ScenarioError, match="hidden_space"):
        load_scenario(p)


def test_every_shipped_scenario_has_a_flight_space_and_hiding_on():
    # (that the flight space then sees no part of the walking person: tests/sim/test_paths.py)
    for p in shipped_scenarios():
        sc = load_scenario(p)
        assert sc.world.flight_space is not None and sc.path.hidden, p.stem


def test_flight_space_and_hiding_margin_are_checked_naming_the_field(tmp_path):
    p = _write(tmp_path, "[world]\nflight_space = { lo = [0, 0, 0], hi = [5, 7, 2] }\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert str(p) in str(err.value) and "flight_space" in str(err.value)
    # A margin below the body's reach (hands and feet swing ~0.55 m from X) could show it.
    fs = "[world]\nflight_space = { lo = [0, 0, 0], hi = [4, 4, 2] }\n"
    p = _write(tmp_path, fs + "[path]\nhidden_margin_m = 0.3\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert str(p) in str(err.value) and "path.hidden_margin_m" in str(err.value)
    p = _write(tmp_path, fs + "[path]\nhidden_margin_m = 0.3\nhidden = false\n")
    assert load_scenario(p).path.hidden_margin_m == 0.3  # nothing to check when not hiding


def test_yaml_files_load_and_syntax_errors_name_the_file(tmp_path):
    p = _write(tmp_path, "name: yml\nseed: 7\npath:\n  curve: bezier\n", "s.yaml")
    sc = load_scenario(p)
    assert (sc.name, sc.seed, sc.path.curve) == ("yml", 7, "bezier")
    bad = _write(tmp_path, "seed = = 3\n", "bad.toml")
    with pytest.raises(ScenarioError, match="bad.toml"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="no such"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="shipped"):
        resolve_scenario("no-such-scenario")


def test_with_seed_changes_only_the_seed():
    sc = load_scenario("corner")
    other = sc.with_seed(42)
    assert other.seed == 42 and isinstance(other, Scenario)
    assert other.model_dump() | {"seed": sc.seed} == sc.model_dump()
