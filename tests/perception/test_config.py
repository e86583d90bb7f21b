"""Configuration files: errors name the file and the field; nothing half-loaded."""

import pytest

from perception.config import Options, load_config
from perception.errors import ConfigError


class Camera(Options):
    width: int
    fov_deg: float = 69.0


class Rig(Options):
    name: str
    camera: Camera


def test_toml_and_yaml_load(tmp_path):
    (tmp_path / "a.toml").write_text('name = "x"\n[camera]\nwidth = 640\n')
    (tmp_path / "a.yaml").write_text("name: x\ncamera:\n  width: 640\n")
    assert load_config(tmp_path / "a.toml", Rig) == load_config(tmp_path / "a.yaml", Rig)


def test_bad_field_names_file_and_field(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\n[camera]\nwidth = "wide"\n')
    with pytest.raises(ConfigError, match=r"bad.toml: field 'camera.width'"):
        load_config(f, Rig)


def test_unknown_field_is_an_error(tmp_path):
    f = tmp_path / "extra.yaml"
    f.write_text("name: x\ncamera: {width: 1}\ncolour: red\n")
    with pytest.raises(ConfigError, match=r"field 'colour'"):
        load_config(f, Rig)


def test_missing_file_and_syntax_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.toml", Rig)
    f = tmp_path / "broken.toml"
    f.write_text("name = \n")
    with pytest.raises(ConfigError, match="broken.toml: cannot parse"):
        load_config(f, Rig)


@pytest.mark.parametrize("name", ["bin.toml", "bin.yaml"])
def test_binary_file_is_named_not_a_traceback(tmp_path, name):
    f = tmp_path / name
    f.write_bytes(b"\xff\xfe\x00\x81 binary")
    with pytest.raises(ConfigError, match=f"{name}: not a UTF-8 text file"):
        load_config(f, Rig)
