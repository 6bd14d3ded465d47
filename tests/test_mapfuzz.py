"""The map file contract under fire: several hundred damaged variants of a map that ``lmap build`` made from the
sample, and every command that opens a map run on each (``tests/mapfuzz.py`` has the variants, the fork server
and the classification). Zero tracebacks, zero runs over 1 GB, and every refusal is one ``error:`` line that
names the rule of docs/map-format.md that refused it. The fast suite runs a seeded sample that holds at least
one variant per rule; ``make test-slow`` runs them all. A table or a command that a later change adds joins
``tests/mapfuzz.py`` (its columns join by themselves: the SQL damage is generated from the schema)."""

from __future__ import annotations

import json
import random
import re
import shutil
import sqlite3
import zlib
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import trimesh

from export import schema
from export.convert import export_map_file
from export.errors import MapFormatError
from export.topomap import _schema_columns, png_problem, read_map, validate_map, write_map
from landmarks.types import LandmarkMap
from tests import mapfuzz
from tests.mapdata import make_landmark_map
from tests.mapfuzz import FuzzRunner, make_variants, summary_table

ROOT = Path(__file__).resolve().parents[1]
SQL_KINDS = ("null", "wrong-type", "out-of-range", "nan-inf")
FAST_SAMPLE_EXTRA = 6  # random variants on top of one per rule and one per category


@pytest.fixture(scope="module")
def base_build(tmp_path_factory) -> Path:
    """``lmap build`` of the sample's frames 0:14: planar, compact and ground landmarks, views, patches, edges."""
    out = mapfuzz.build_base(tmp_path_factory.mktemp("mapfuzz") / "base")
    validate_map(out / "map.lmap")
    connection = sqlite3.connect(out / "map.lmap")
    kinds = {k for (k,) in connection.execute("SELECT kind FROM landmarks")}
    counts = {t: connection.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in schema.TABLES}
    connection.close()
    assert kinds >= {"planar", "compact", "ground"}, kinds
    assert all(counts.values()), counts  # every table has rows to damage
    assert counts["walks"] == 1  # a one-walk build: one walk row (tests/mapfuzz.walks_variants adds a second)
    return out


@pytest.fixture(scope="module")
def runner(base_build, tmp_path_factory):
    fuzz = FuzzRunner(base_build, tmp_path_factory.mktemp("mapfuzz-runs"))
    yield fuzz
    fuzz.close()


def test_the_document_lists_the_rules_the_validator_checks():
    """docs/map-format.md's numbered list is export.schema.RULES, word for word and in order."""
    text = (ROOT / "docs" / "map-format.md").read_text()
    assert f"schema {schema.SCHEMA_VERSION}" in text.splitlines()[0]
    section = text.split("## Rules", 1)[1].split("\n## ", 1)[0]
    listed = re.findall(r"^(\d+)\. \*\*([a-z][a-z -]*)\*\*: (.*)$", section, flags=re.M)
    assert [(int(n), name, words) for n, name, words in listed] == [
        (i, name, words + ".") for i, (name, words) in enumerate(schema.RULES, 1)]
    assert mapfuzz.rules_of_the_document() == list(schema.RULE_NAMES)


def test_every_column_gets_every_kind_of_damage(base_build):
    variants = make_variants(base_build / "map.lmap")
    assert len(variants) >= 300
    kinds = defaultdict(set)
    for v in variants:
        kinds[v.target].add(v.category)
    missing = []
    for table, columns in _schema_columns().items():
        for column, _declared, _nullable in columns:
            target = f"{table}.{column}"
            is_reference = target in mapfuzz.REFERENCES or column == schema.PRIMARY_KEYS[table] or table == "meta"
            wanted = set(SQL_KINDS) | ({"dangling"} if is_reference else set())  # dangling: only where ids are
            if column == schema.PRIMARY_KEYS[table] and table != "meta":
                # SQLite cannot store NULL, text, a real or infinity in an INTEGER PRIMARY KEY (the rowid); a
                # table whose id is not its primary key is refused by the rule "tables" (a variant below)
                wanted = {"out-of-range", "dangling"}
            if not wanted <= kinds[target]:
                missing.append(f"{target}: {sorted(wanted - kinds[target])}")
    assert not missing, missing
    categories = Counter(v.category for v in variants)
    assert categories["truncate"] >= 40 and categories["byteflip"] >= 50 and categories["png"] >= 15, categories
    assert any("keyframes without primary key" in v.name for v in variants)


def fast_sample(variants: list, seed: int = 0) -> list:
    """One variant per expected rule, one per category, and a few more, chosen with a fixed seed."""
    rng = random.Random(seed)
    by_rule, by_category = defaultdict(list), defaultdict(list)
    for v in variants:
        by_rule[v.expect].append(v)
        by_category[v.category].append(v)
    chosen = {rng.choice(group).name: None for _rule, group in sorted(by_rule.items(), key=lambda kv: str(kv[0]))}
    chosen.update({rng.choice(group).name: None for _c, group in sorted(by_category.items())})
    chosen.update({v.name: None for v in rng.sample(variants, FAST_SAMPLE_EXTRA)})
    named = {v.name: v for v in variants}
    return [named[name] for name in chosen]


def run_all(runner: FuzzRunner, variants: list) -> list:
    outcomes = [runner.run_variant(v) for v in variants]
    print("\n" + summary_table(outcomes))
    return outcomes


def assert_no_failures(outcomes: list) -> None:
    failures = [f"{o.variant.name}: {o.rule}" for o in outcomes if o.outcome == "failure"]
    assert not failures, f"{len(failures)} of {len(outcomes)} variants failed:\n" + "\n".join(failures[:40]) + \
        "\n" + summary_table(outcomes)
    assert max(o.max_rss_mb for o in outcomes) <= mapfuzz.MAX_RSS_MB


def test_a_seeded_sample_of_damaged_maps(runner, base_build):
    variants = make_variants(base_build / "map.lmap")
    sample = fast_sample(variants)
    outcomes = run_all(runner, sample)
    assert_no_failures(outcomes)
    refused_by = {o.rule for o in outcomes if o.outcome == "refused"}
    assert refused_by == set(schema.RULE_NAMES), f"rules that refused nothing: {set(schema.RULE_NAMES) - refused_by}"
    assert any(o.outcome == "accepted" for o in outcomes)


@pytest.mark.slow
def test_every_damaged_map(runner, base_build):
    outcomes = run_all(runner, make_variants(base_build / "map.lmap"))
    assert len(outcomes) >= 300
    assert_no_failures(outcomes)
    assert {o.rule for o in outcomes if o.outcome == "refused"} == set(schema.RULE_NAMES)


# ----------------------------------------------------------------------- the pieces, without the commands


def test_a_png_bomb_is_refused_from_its_header_alone(tmp_path, base_build):
    """30000 x 30000 in a few kB: refused before a byte is inflated (the check reads 33 bytes)."""
    bomb = mapfuzz.png_bomb(30000, 30000, rows=2)
    assert len(bomb) < 10_000
    assert "30000x30000 by its header" in png_problem(bomb, 30000, 30000)
    path = tmp_path / "map.lmap"
    shutil.copy(base_build / "map.lmap", path)
    mapfuzz.set_png(1, bomb, set_size=True)(path)
    with pytest.raises(MapFormatError, match=r"patch_id=1: png is 30000x30000 by its header.*\(rule: patches\)"):
        read_map(path)


def test_png_check_bounds_what_it_inflates():
    """A 64 x 64 header whose data inflates to 200 MB: refused after at most one step past 12 kB."""
    compressor = zlib.compressobj(9)
    data = b"".join(compressor.compress(b"\x00" * 1_000_000) for _ in range(200)) + compressor.flush()
    problem = png_problem(mapfuzz.png_file(64, 64, data), 64, 64)
    assert problem == f"inflates to more than the {64 * (1 + 3 * 64)} bytes its header allows"
    assert png_problem(mapfuzz.valid_png(5, 3), 5, 3) is None
    assert "colour type 0" in png_problem(mapfuzz.valid_png(5, 3, colour_type=0), 5, 3)


def test_the_writer_publishes_only_what_the_validator_accepts(tmp_path):
    """A histogram that sums to 2 passes the in-memory checks; the validator, run on the temporary file before
    the rename, refuses it and the previous map stays."""
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=1), path)
    before = path.read_bytes()
    bad = make_landmark_map(seed=2)
    bad.landmarks[0].hsv_histogram = bad.landmarks[0].hsv_histogram * 2
    with pytest.raises(ValueError, match=r"landmarks row landmark_id=10: hsv_histogram sums to 2.*\(rule: histograms\)"):
        write_map(bad, path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["map.lmap"]


def test_an_empty_map_is_valid_and_exports_everywhere(tmp_path):
    path = tmp_path / "empty.lmap"
    write_map(LandmarkMap(units="unscaled", cameras=[], keyframes=[], landmarks=[], points=[], views=[], patches=[],
                          edges=[], meta={}), path)
    assert validate_map(path).n_landmarks == 0
    for fmt in ("json", "glb", "ply"):
        export_map_file(path, tmp_path / f"empty.{fmt}", fmt)
    scene = trimesh.load(tmp_path / "empty.glb")
    assert isinstance(scene, trimesh.Scene) and scene.is_empty
    assert json.loads((tmp_path / "empty.json").read_text())["landmarks"] == []


# ------------------------------------------------------- the same real build: its recorded options and localize's log

GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d|DenseQRSolver|Ceres Solver|pycolmap", re.M)


def test_the_build_records_the_options_it_was_built_with(base_build):
    from landmarks.landmark_options import LandmarkOptions
    from landmarks.options import DetectorOptions
    from mapper.landmark_step import recorded_build_options
    from mapper.sfm.options import SfmOptions

    sfm_defaults = SfmOptions()
    expected = recorded_build_options(LandmarkOptions(), DetectorOptions(), {
        "max_num_features": sfm_defaults.max_num_features, "sift_peak_threshold": sfm_defaults.sift_peak_threshold})
    assert read_map(base_build / "map.lmap").build_options == expected
    assert validate_map(base_build / "map.lmap").option_sections == ["detector", "features", "patches"]


def test_localize_keeps_pycolmaps_log_off_the_console(base_build, tmp_path):
    """glog at its most verbose (GLOG_v=3: Ceres' solver reports, ~90 lines a query): none on stderr, all in
    RESULTS.pycolmap.log; a log file that lmap did not write is never replaced."""
    import os
    import subprocess
    import sys

    lmap = str(Path(sys.executable).with_name("lmap"))
    results = tmp_path / "out" / "results.jsonl"
    command = [lmap, "localize", str(base_build / "map.lmap"), str(mapfuzz.SAMPLE / "images" / mapfuzz.QUERY_NAME),
               "-o", str(results), "--quiet"]
    run = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "GLOG_v": "3"}, timeout=300)
    assert run.returncode == 0, run.stderr
    assert not GLOG_LINE.search(run.stderr), run.stderr[:2000]
    assert "warning" not in run.stderr  # the map records its options
    record = json.loads(results.read_text())
    assert record["localized"] and record["walk"] == read_map(base_build / "map.lmap").walks[0].label == "hololens-000"
    log = tmp_path / "out" / "results.pycolmap.log"
    text = log.read_text()
    assert text.startswith("# lmap localize: pycolmap's log") and len(GLOG_LINE.findall(text)) >= 10, text[:500]
    log.write_text("my notes\n")  # no longer lmap's: refused before any work, the results file left as it was
    before = results.read_bytes()
    refused = subprocess.run(command, capture_output=True, text=True, timeout=300)
    lines = [line for line in refused.stderr.splitlines() if line.strip()]
    assert refused.returncode == 1 and len(lines) == 1 and "results.pycolmap.log exists and is not a localize log" \
        in lines[0], refused.stderr
    assert log.read_text() == "my notes\n" and results.read_bytes() == before
