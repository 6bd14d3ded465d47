"""Full recorded walks from ../shared/data: the whole walk in ONE accurate map (slow: minutes each)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from mapper.cli import main

pytestmark = pytest.mark.slow


def build_and_evaluate(root, out):
    result = CliRunner().invoke(main, ["build", str(root / "images"), "--calibration", str(root / "K.txt"),
                                       "--align-to", str(root / "poses.txt"), "-o", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["evaluate-map", str(out), "--gt", str(root / "poses.txt"), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output), json.loads((out / "manifest.json").read_text())


def test_hololens_whole_walk_in_one_model(hololens_dir, tmp_path):
    figures, manifest = build_and_evaluate(hololens_dir, tmp_path / "out")
    assert figures["registered"] == figures["frames"] == 296
    assert figures["ate_rmse_m"] < 0.08  # plain pycolmap: 4-5 models; the global mapper: > 1 m
    assert manifest["alignment"]["residual_rmse"] < 0.08


def test_kitti_forward_drive(kitti_dir, tmp_path):
    figures, _ = build_and_evaluate(kitti_dir, tmp_path / "out")
    assert figures["registered"] >= 0.95 * figures["frames"]
    assert figures["longest_unregistered_run"] <= 3
    assert figures["ate_rmse_m"] < 1.0  # metres over a ~150 m drive
