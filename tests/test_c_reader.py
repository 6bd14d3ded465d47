"""The map is portable: export/c/lmap_read.c, compiled with the system compiler against libsqlite3, prints
the same landmarks, keyframes and edges as the Python reader. Skips (with the reason) when there is no C
compiler or no SQLite headers (Debian: gcc libc6-dev libsqlite3-dev)."""

from __future__ import annotations

import random
import re
import shutil
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest

from export.topomap import open_map, write_map
from tests.make_golden import GOLDEN
from tests.mapdata import make_landmark_map
from tests.mapfuzz import file_variants, relax_schema

SOURCE = Path(__file__).resolve().parents[1] / "export" / "c" / "lmap_read.c"
PROBE = "#include <sqlite3.h>\nint main(void) { return sqlite3_libversion_number() > 0 ? 0 : 1; }\n"


@pytest.fixture(scope="module")
def lmap_read(tmp_path_factory) -> Path:
    compiler = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH; Debian: apt-get install gcc libc6-dev")
    build = tmp_path_factory.mktemp("c-reader")
    (build / "probe.c").write_text(PROBE)
    probe = subprocess.run([compiler, "probe.c", "-o", "probe", "-lsqlite3"], cwd=build, capture_output=True,
                           text=True)
    if probe.returncode != 0:
        first = (probe.stderr.strip().splitlines() or ["?"])[0]
        pytest.skip(f"{compiler} cannot build against libsqlite3 (Debian: apt-get install libsqlite3-dev): {first}")
    # The real program must build without warnings: a failure here is a test failure, not a skip.
    compiled = subprocess.run([compiler, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", str(SOURCE), "-o",
                               "lmap_read", "-lsqlite3"], cwd=build, capture_output=True, text=True)
    assert compiled.returncode == 0, compiled.stderr
    return build / "lmap_read"


def f6(*values: float) -> str:
    return " ".join(f"{float(v):.6f}" for v in values)


def python_listing(path: Path) -> str:
    """What lmap_read prints, produced from the Python reader (the format is in lmap_read.c's header)."""
    with open_map(path) as reader:
        summary = reader.summary()
        keyframes, landmarks, views = reader.keyframes(), reader.landmarks(), reader.views()
        points, patches, edges = reader.points(), reader.patches(), reader.edges()
    lines = [f"format {summary.format} {summary.schema_version}", f"units {summary.units}",
             f"counts cameras {summary.n_cameras} keyframes {summary.n_keyframes} landmarks {summary.n_landmarks} "
             f"views {summary.n_views} points {summary.n_points} patches {summary.n_patches} edges {summary.n_edges}"]
    for k in keyframes:
        lines.append(f"keyframe {k.keyframe_id} {k.name} index {k.index} position {f6(*k.world_from_cam[:3, 3])}")
    axes_of = {}
    for lm in landmarks:
        axes_of[lm.landmark_id] = lm.axes
        normal = "none" if lm.normal is None else f6(*lm.normal)
        n_views = sum(v.landmark_id == lm.landmark_id for v in views)
        n_points = sum(p.landmark_id == lm.landmark_id for p in points)
        n_patches = sum(p.landmark_id == lm.landmark_id for p in patches)
        lines.append(f"landmark {lm.landmark_id} {lm.kind} center {f6(*lm.center)} extent {f6(*lm.extent)} "
                     f"axis0 {f6(*lm.axes[:, 0])} normal {normal} size {f6(lm.size)} num_views {lm.num_views} "
                     f"views {n_views} points {n_points} patches {n_patches} colour {lm.colour_name}")
    for e in edges:
        offset_in_a = axes_of[e.landmark_a].T @ e.offset
        lines.append(f"edge {e.kind} {e.landmark_a} {e.landmark_b} weight {f6(e.weight)} distance {f6(e.distance)} "
                     f"offset_a {f6(*offset_in_a)}")
    return "\n".join(lines) + "\n"


def run_reader(lmap_read: Path, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(lmap_read), str(path)], capture_output=True, text=True, errors="replace", timeout=30)


@pytest.mark.parametrize("seed", [0, 11])
def test_c_reader_prints_what_the_python_reader_reads(lmap_read, tmp_path, seed):
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=seed, n_landmarks=7, n_keyframes=9), path)
    result = run_reader(lmap_read, path)
    assert result.returncode == 0, result.stderr
    expected = python_listing(path)
    assert result.stdout.splitlines() == expected.splitlines()
    assert sum(line.startswith("landmark ") for line in result.stdout.splitlines()) == 7


def test_c_reader_on_the_golden_map(lmap_read):
    result = run_reader(lmap_read, GOLDEN)
    assert result.returncode == 0, result.stderr
    assert result.stdout == python_listing(GOLDEN)
    assert ("landmark 2 compact center 1.500000 0.500000 2.000000 extent 0.400000 0.400000 0.800000 "
            "axis0 0.000000 1.000000 0.000000 normal none size 0.800000 num_views 2 views 2 points 2 patches 1 "
            "colour blue") in result.stdout.splitlines()


def test_c_reader_refuses_an_unknown_major_version(lmap_read, tmp_path):
    path = tmp_path / "future.lmap"
    shutil.copy(GOLDEN, path)
    connection = sqlite3.connect(path)
    connection.execute("UPDATE meta SET value = '2.0' WHERE key = 'schema_version'")
    connection.execute("PRAGMA user_version = 2000")
    connection.commit()
    connection.close()
    result = run_reader(lmap_read, path)
    assert result.returncode == 3 and result.stdout == ""
    assert "schema version 2.0" in result.stderr and "major version 1" in result.stderr


def test_c_reader_rejects_files_that_are_not_maps(lmap_read, tmp_path):
    text = tmp_path / "notes.lmap"
    text.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    result = run_reader(lmap_read, text)
    assert result.returncode == 1 and "lmap_read:" in result.stderr
    truncated = tmp_path / "truncated.lmap"
    truncated.write_bytes(GOLDEN.read_bytes()[: 3 * 4096])
    assert run_reader(lmap_read, truncated).returncode == 1


def one_refusal(result: subprocess.CompletedProcess) -> str:
    """Exit 1 and one ``lmap_read: ...`` line on stderr: a refusal, never a crash."""
    assert result.returncode == 1, (result.returncode, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("lmap_read: "), result.stderr
    return lines[0]


@pytest.mark.parametrize("table, column", [("keyframes", "name"), ("landmarks", "kind"), ("landmarks", "colour_name"),
                                           ("landmark_edges", "kind")])
def test_c_reader_refuses_a_null_text(lmap_read, tmp_path, table, column):
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=2), path)
    relax_schema(path)  # a hostile writer's schema, without NOT NULL
    connection = sqlite3.connect(path)
    connection.execute(f"UPDATE {table} SET {column} = NULL WHERE rowid = (SELECT MAX(rowid) FROM {table})")
    connection.commit()
    connection.close()
    line = one_refusal(run_reader(lmap_read, path))
    assert f"NULL text: {table}.{column}" in line


def test_c_reader_refuses_a_partly_null_normal(lmap_read, tmp_path):
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=2), path)
    relax_schema(path)
    connection = sqlite3.connect(path)
    connection.execute("UPDATE landmarks SET normal_y = NULL WHERE kind = 'planar'")
    connection.commit()
    connection.close()
    assert "partly NULL" in one_refusal(run_reader(lmap_read, path))


def test_c_reader_refuses_truncated_files_and_survives_byte_flips(lmap_read, tmp_path):
    """Truncations at many offsets: one clear line each; byte flips anywhere: never a crash."""
    source = tmp_path / "source.lmap"
    write_map(make_landmark_map(seed=5, n_landmarks=7), source)
    variants = file_variants(source, random.Random(0))
    assert sum(v.category == "truncate" for v in variants) >= 40
    for variant in variants:
        path = tmp_path / "variant.lmap"
        shutil.copy(source, path)
        variant.damage(path)
        result = run_reader(lmap_read, path)
        assert result.returncode >= 0, f"{variant.name}: killed by signal {-result.returncode}"
        if variant.category == "truncate":
            line = one_refusal(result)
            assert re.search(r"truncated|not a landmark map|not an SQLite", line), (variant.name, line)
        elif result.returncode != 0:
            assert result.returncode in (1, 3), (variant.name, result.returncode, result.stderr)
            assert len(result.stderr.strip().splitlines()) == 1, (variant.name, result.stderr)
