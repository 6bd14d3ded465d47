"""The options a map was built with (schema 1.3, table ``build_options``): written and read back with their types,
refused when hostile (rule ``options``), absent from a 1.2 file, and repeated by the localizer (its detector, SIFT
and patch test), with explicit overrides and one warning for a map that records none. The build writes them:
tests/test_mapfuzz.py checks a real build's table and the CLI's warning and log file on it."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import pytest

from export import schema
from export.errors import MapFormatError
from export.topomap import open_map, read_map, validate_map, write_map
from landmarks.landmark_options import LandmarkOptions
from landmarks.options import DetectorOptions
from mapper.errors import InputError
from mapper.landmark_step import RECORDED_PATCH_OPTIONS, recorded_build_options
from mapper.localize import Localizer, LocalizeOptions
from mapper.map_options import query_options_from_map
from mapper.sfm.options import SfmOptions
from tests.mapdata import make_landmark_map

RECORDED = {"detector": {**DetectorOptions().to_dict(), "fast_threshold": 45, "fast_type": "9_16", "lk_weights": "log",
                         "cluster_merge": False, "pyramid_sigma": 1},
            "features": {"max_num_features": 1000, "sift_peak_threshold": 0.004},
            "patches": {"patch_histogram_min": 0.5, "patch_ncc_min": 0.6, "patch_ncc_size": 16,
                        "patch_linkage": "average"}}


@pytest.fixture
def options_map(tmp_path) -> Path:
    landmark_map = make_landmark_map(seed=4)
    landmark_map.build_options = RECORDED
    path = tmp_path / "map.lmap"
    write_map(landmark_map, path)
    return path


def execute(path: Path, *statements) -> None:
    connection = sqlite3.connect(path)
    for statement in statements:
        connection.execute(*statement) if isinstance(statement, tuple) else connection.execute(statement)
    connection.commit()
    connection.close()


def test_build_options_round_trip_with_their_types(options_map):
    back = read_map(options_map).build_options
    assert back == RECORDED
    detector = back["detector"]
    assert type(detector["fast_threshold"]) is int and type(detector["cluster_merge"]) is bool
    assert type(detector["pyramid_sigma"]) is int and type(back["features"]["sift_peak_threshold"]) is float
    with open_map(options_map) as reader:
        assert reader.summary().option_sections == ["detector", "features", "patches"]
        assert reader.schema_version == (1, schema.SCHEMA_MINOR) and schema.SCHEMA_MINOR >= 3
    rows = sqlite3.connect(options_map).execute("SELECT section, name, value FROM build_options "
                                                "WHERE name IN ('fast_type', 'cluster_merge')").fetchall()
    assert sorted(rows) == [("detector", "cluster_merge", "false"), ("detector", "fast_type", '"9_16"')]


def test_a_1_2_file_has_no_build_options_and_stays_valid(options_map):
    execute(options_map, "DROP TABLE build_options", "UPDATE meta SET value = '1.2' WHERE key = 'schema_version'",
            "PRAGMA user_version = 1002")
    assert validate_map(options_map).option_sections == []
    assert read_map(options_map).build_options == {}


def test_a_1_3_file_without_the_table_is_refused(options_map):
    execute(options_map, "DROP TABLE build_options")
    with pytest.raises(MapFormatError, match=r"table build_options is missing \(rule: tables\)"):
        validate_map(options_map)


@pytest.mark.parametrize("section, name, value, problem", [
    ("detector", "fast_threshold", "256", r"'256' is above 255 \(allowed: int >= 0 and <= 255\)"),
    ("detector", "fast_threshold", "30.0", "is not an integer"),
    ("detector", "fast_threshold", "true", "is not an integer"),
    ("detector", "lk_window", "8", "is not odd"),
    ("detector", "fast_type", '"FAST-10"', "is not one of 10_16, 9_16, 7_12, 5_8"),
    ("detector", "cluster_merge", "0", "is not true or false"),
    ("detector", "box_shrink", "1", "is above or at 1"),
    ("features", "sift_peak_threshold", "0", "is below or at 0"),
    ("features", "sift_peak_threshold", "NaN", "is not JSON text"),
    ("features", "max_num_features", "1e999", "is not a finite number"),
    ("patches", "patch_ncc_size", "[16]", "is not one number, true, false or a string"),
    ("patches", "patch_linkage", "ward", "is not JSON text"),
    ("planner", "anything", "{}", "is not one number"),  # an unknown option's value is still one JSON scalar
    ("detector", "fast_threshold", "1" * 1001, "a text of 1001 characters"),
])
def test_a_hostile_value_is_refused_by_the_rule_options(options_map, section, name, value, problem):
    execute(options_map, ("INSERT OR REPLACE INTO build_options (option_id, section, name, value) VALUES ("
                          "(SELECT option_id FROM build_options WHERE section = ? AND name = ?), ?, ?, ?)",
                          (section, name, section, name, value)))
    with pytest.raises(MapFormatError, match=rf"build_options row option_id=\d+: {section}\.{name} = .*{problem}"):
        validate_map(options_map)
    try:
        validate_map(options_map)
    except MapFormatError as error:
        assert error.rule == "options" and "\n" not in str(error)


def test_unknown_sections_and_names_are_read_and_ignored(options_map):
    execute(options_map, "INSERT INTO build_options (section, name, value) VALUES ('detector', 'new_option', '7')",
            "INSERT INTO build_options (section, name, value) VALUES ('planner', 'speed', '\"fast\"')")
    back = read_map(options_map).build_options
    assert back["detector"]["new_option"] == 7 and back["planner"] == {"speed": "fast"}
    localizer = Localizer.from_map(options_map)
    assert localizer._detector_options.fast_threshold == 45


def test_the_writer_refuses_options_that_are_not_json_scalars(tmp_path):
    landmark_map = make_landmark_map(seed=5)
    for bad in ({"detector": {"fast_threshold": float("nan")}}, {"detector": {"x": [1]}}, {"two words": {"a": 1}},
                {"detector": 3}):
        landmark_map.build_options = bad
        with pytest.raises(ValueError, match="build_options|build option"):
            write_map(landmark_map, tmp_path / "map.lmap")
    landmark_map.build_options = {"detector": {"fast_threshold": 300}}
    with pytest.raises(ValueError, match=r"fast_threshold = '300' is above 255.*\(rule: options\)"):
        write_map(landmark_map, tmp_path / "map.lmap")
    assert not (tmp_path / "map.lmap").exists()


# --------------------------------------------------------------------------- the spec against lmap's options


def numeric_edges(spec: schema.OptionSpec) -> list:
    """The extreme values the spec accepts (closed bounds; an open bound moved inside by a little)."""
    values = []
    for bound, is_open, inward in ((spec.low, spec.low_open, 1), (spec.high, spec.high_open, -1)):
        if bound is None:
            continue
        value = bound + inward * (1 if spec.kind == "int" else 1e-6) if is_open else bound
        if spec.kind == "int":
            value = int(value)
            if spec.odd and value % 2 == 0:
                value += inward
        assert spec.problem(value) is None, (spec.name, value)
        values.append(value)
    return values


def test_the_spec_covers_the_options_lmap_records_and_their_defaults():
    by_section = {s: {o.name: o for o in schema.BUILD_OPTIONS if o.section == s} for s in schema.BUILD_OPTION_SECTIONS}
    assert set(by_section["detector"]) == {f.name for f in dataclasses.fields(DetectorOptions)}
    assert set(by_section["patches"]) == set(RECORDED_PATCH_OPTIONS)
    assert set(by_section["features"]) <= {f.name for f in dataclasses.fields(SfmOptions)}
    recorded = recorded_build_options(LandmarkOptions(), DetectorOptions(),
                                      {"max_num_features": SfmOptions().max_num_features,
                                       "sift_peak_threshold": SfmOptions().sift_peak_threshold})
    assert set(recorded) == set(schema.BUILD_OPTION_SECTIONS)
    for section, options in recorded.items():
        assert set(options) == set(by_section[section]), section
        for name, value in options.items():
            assert by_section[section][name].problem(value) is None, (section, name, value)


def test_every_value_the_spec_accepts_makes_valid_options():
    """The localizer builds DetectorOptions from the map: whatever the rule lets through must pass their checks."""
    for spec in schema.BUILD_OPTIONS:
        values = [*spec.choices] if spec.kind == "word" else [True, False] if spec.kind == "bool" else numeric_edges(spec)
        for value in values:
            if spec.section == "detector":
                DetectorOptions(**{spec.name: value}).validate()
            elif spec.section == "patches":
                LandmarkOptions(**{spec.name: value}).validate()
    docs = (Path(__file__).resolve().parents[1] / "docs" / "map-format.md").read_text()
    for spec in schema.BUILD_OPTIONS:
        assert f"| `{spec.section}` | `{spec.name}` | {spec.kind} | {spec.range_text()} |" in docs, spec.name


# ------------------------------------------------------------------------------------ the localizer uses them


def test_the_localizer_repeats_the_maps_options(options_map):
    localizer = Localizer.from_map(options_map)
    detector = localizer._detector_options
    assert (detector.fast_threshold, detector.fast_type, detector.lk_weights, detector.cluster_merge) == (
        45, "9_16", "log", False)
    o = localizer.options
    assert (o.sift_peak_threshold, o.max_features) == (0.004, 1000)
    assert (o.patch_histogram_min, o.patch_ncc_min, o.patch_ncc_size) == (0.5, 0.6, 16)
    assert all(len(vectors[0]) == 16 * 16 for _, vectors in localizer.landmark_patches.values())


def test_explicit_options_override_the_maps(options_map):
    given = LocalizeOptions(sift_peak_threshold=0.01, max_features=500, patch_ncc_size=24)
    localizer = Localizer.from_map(options_map, given, detector_options=DetectorOptions(fast_threshold=20))
    o = localizer.options
    assert (o.sift_peak_threshold, o.max_features, o.patch_ncc_size) == (0.01, 500, 24)
    assert o.patch_ncc_min == 0.6  # left at its default: the map's
    assert localizer._detector_options.fast_threshold == 20
    # more query features than the map's frames had: capped at the map's
    assert Localizer.from_map(options_map, LocalizeOptions(max_features=8000)).options.max_features == 1000
    plain = Localizer.from_map(options_map, map_options=False)
    assert plain.options == LocalizeOptions() and plain._detector_options == DetectorOptions()


def test_a_map_without_options_falls_back_to_the_defaults_with_one_warning(options_map, capfd, monkeypatch):
    import mapper.console

    monkeypatch.setattr(mapper.console, "_console", None)  # a console on the captured stderr
    execute(options_map, "DROP TABLE build_options", "UPDATE meta SET value = '1.2' WHERE key = 'schema_version'",
            "PRAGMA user_version = 1002")
    localizer = Localizer.from_map(options_map)
    mapper.console.console().flush()
    warnings = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert len(warnings) == 1 and "records no build options (a map file before schema 1.3)" in warnings[0]
    assert localizer.options == LocalizeOptions() and localizer._detector_options == DetectorOptions()


def test_a_map_with_some_sections_warns_about_the_others(capfd, monkeypatch):
    import mapper.console

    monkeypatch.setattr(mapper.console, "_console", None)
    options, detector = query_options_from_map({"patches": RECORDED["patches"]}, LocalizeOptions())
    mapper.console.console().flush()
    err = capfd.readouterr().err
    assert "records no detector, features options" in err and err.count("\n") == 1
    assert options.patch_ncc_size == 16 and detector == DetectorOptions()


def test_unusable_options_in_a_map_made_in_memory_are_an_input_error():
    with pytest.raises(InputError, match="recorded detector options are not usable.*lk_window"):
        query_options_from_map({"detector": {"lk_window": 4}}, LocalizeOptions())
