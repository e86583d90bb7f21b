"""The light transport's persistent cache: a hit reproduces the build bit for bit, anything
the precomputation depends on misses, and a damaged or foreign entry is rebuilt."""

import dataclasses
import logging
import shutil

import numpy as np
import pytest

from sim.reference import corridor_and_room, standing_person
from sim.transport import LightTransport, TransportOptions, cache_directory, cache_key

#: Coarse enough to build in well under a second: the cache, not the physics, is under test.
TINY = {"patch_size": 1.0, "perturbation_patch_size": 1.0, "relay_texel": 0.25,
        "relay_sample": 0.5, "relay_direct": 0.5, "relay_indirect": 0.5, "other_texel": 1.0,
        "map_size": 8, "field_spacing": 0.5}


def options(tmp_path, **kw):
    return TransportOptions(**{**TINY, **kw}, cache_dir=str(tmp_path))


@pytest.fixture(scope="module")
def scene():
    return corridor_and_room()


@pytest.fixture(scope="module")
def built(scene, tmp_path_factory):
    """The corridor scene built twice into one cache directory: (directory, first, second)."""
    d = tmp_path_factory.mktemp("cache")
    return d, LightTransport(scene, options(d)), LightTransport(scene, options(d))


def test_second_build_loads_and_gives_identical_radiance(built):
    d, first, second = built
    assert not first.cache_hit and second.cache_hit
    assert second.cache_path == first.cache_path and first.cache_path.parent == d
    assert [p.name for p in d.iterdir()] == [first.cache_path.name]  # no temporary left
    np.testing.assert_array_equal(second.background_flat, first.background_flat)
    for x, y in ((2.0, 6.0), (2.0, 4.8)):
        person = standing_person(x, y)
        a, b = first.radiance_flat(person), second.radiance_flat(person)
        assert np.abs(a - first.background_flat).max() > 0  # the person changes something
        np.testing.assert_array_equal(b, a)
    # the form factors are rebuilt on demand after a hit, equal to the first build's
    np.testing.assert_array_equal(second.form_factors, first.form_factors)


def test_a_changed_albedo_or_option_misses(scene, built, tmp_path):
    d, first, _ = built
    rects = list(scene.rects)
    k = next(i for i, r in enumerate(rects) if r.relay)
    rects[k] = dataclasses.replace(rects[k], albedo=rects[k].albedo * 0.9)
    darker = dataclasses.replace(scene, rects=rects)
    assert cache_key(darker, first.options) != cache_key(scene, first.options)
    # the cache's own options and the scene's name are not part of the key
    assert cache_key(scene, options(tmp_path)) == cache_key(scene, first.options)
    assert cache_key(dataclasses.replace(scene, name="other"), first.options) == \
        cache_key(scene, first.options)
    assert cache_key(scene, options(d, map_size=12)) != cache_key(scene, first.options)
    shutil.copy(first.cache_path, tmp_path / first.cache_path.name)
    lt = LightTransport(darker, options(tmp_path))
    assert not lt.cache_hit and lt.cache_path.is_file()
    assert np.all(lt.background[rects[k].name] < first.background[rects[k].name])


def test_a_truncated_entry_is_rebuilt_with_a_warning(scene, built, tmp_path, caplog):
    _, first, _ = built
    path = tmp_path / first.cache_path.name
    data = first.cache_path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING, logger="sim.transport"):
        lt = LightTransport(scene, options(tmp_path))
    assert not lt.cache_hit
    assert any("rebuilding" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(lt.background_flat, first.background_flat)
    assert LightTransport(scene, options(tmp_path)).cache_hit  # the rewritten entry loads


def test_an_entry_under_another_key_is_not_trusted(scene, built, tmp_path, caplog):
    _, first, _ = built
    rects = list(scene.rects)
    rects[0] = dataclasses.replace(rects[0], albedo=rects[0].albedo * 0.5)
    other = dataclasses.replace(scene, rects=rects)
    # the first scene's entry planted under the other scene's name
    shutil.copy(first.cache_path, tmp_path / f"{cache_key(other, first.options)}.npz")
    with caplog.at_level(logging.WARNING, logger="sim.transport"):
        lt = LightTransport(other, options(tmp_path))
    assert not lt.cache_hit
    assert any("another key" in r.getMessage() for r in caplog.records)


def test_the_cache_switches_off_and_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PATHFINDER_CACHE", str(tmp_path))
    assert cache_directory(TransportOptions()) == tmp_path / "transport"
    assert cache_directory(TransportOptions(cache_dir=str(tmp_path / "x"))) == tmp_path / "x"
    assert cache_directory(TransportOptions(cache=False)) is None
    monkeypatch.setenv("PATHFINDER_CACHE", "off")
    assert cache_directory(TransportOptions()) is None
    monkeypatch.delenv("PATHFINDER_CACHE")
    assert cache_directory(TransportOptions()).parts[-3:] == (".cache", "pathfinder",
                                                              "transport")
    # where the cache lives changes no result: not in the options' dump (scenario digests)
    assert TransportOptions(cache=False, cache_dir="/x").model_dump() == \
        TransportOptions().model_dump()


def test_an_unwritable_directory_only_warns(scene, tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="sim.transport"):
        lt = LightTransport(scene, options(blocker / "sub"))
    assert not lt.cache_hit
    assert any("cannot write" in r.getMessage() for r in caplog.records)
