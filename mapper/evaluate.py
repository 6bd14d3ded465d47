"""``lmap evaluate-map``: how much of the walk a map holds and how accurate it is against ground truth."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from mapper.errors import InputError
from mapper.poses import read_pose_file, trajectory_error
from mapper.traversal import longest_missing_run


@dataclass
class MapEvaluation:
    frames: int  # frames in the build's input
    registered: int  # frames with a pose in the map
    frames_with_ground_truth: int  # registered frames that the ground truth names
    longest_unregistered_run: int  # most consecutive input frames without a pose
    ate_rmse_m: float  # RMSE of camera centres after a Sim3 alignment onto the ground truth
    ate_median_m: float
    ate_max_m: float
    sim3_scale: float  # scale of that alignment (1.0 for a map built with --align-to on metric poses)
    units: str

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        return "\n".join([
            f"registered frames          {self.registered}/{self.frames}",
            f"longest unregistered run   {self.longest_unregistered_run}",
            f"ATE (RMSE after Sim3)      {self.ate_rmse_m:.4f} m  over {self.frames_with_ground_truth} frames",
            f"ATE median / max           {self.ate_median_m:.4f} / {self.ate_max_m:.4f} m",
            f"Sim3 scale to ground truth {self.sim3_scale:.4f}  (map units: {self.units})",
        ])


def load_build(out_dir: Path) -> tuple[dict, dict]:
    """The manifest and the keyframe poses of a finished build."""
    out_dir = Path(out_dir)
    manifest_path = out_dir / "manifest.json"
    if not manifest_path.is_file():
        partial = out_dir.with_name(out_dir.name + ".partial")
        hint = f" ({partial} holds an unfinished one)" if partial.exists() else ""
        raise InputError(f"{out_dir} is not a finished lmap build: no manifest.json{hint}")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{manifest_path} is not valid JSON ({error})") from None
    return manifest, read_pose_file(out_dir / "keyframes.txt")


def evaluate_map(out_dir: Path, ground_truth: Path) -> MapEvaluation:
    manifest, keyframes = load_build(out_dir)
    reference = read_pose_file(ground_truth)
    names = manifest["input"]["frame_names"]
    ate = trajectory_error(keyframes, reference)
    return MapEvaluation(frames=len(names), registered=len(keyframes), frames_with_ground_truth=ate.num_frames,
                         longest_unregistered_run=longest_missing_run(names, set(names) - set(keyframes)),
                         ate_rmse_m=ate.rmse, ate_median_m=ate.median, ate_max_m=ate.max,
                         sim3_scale=ate.alignment.scale, units=manifest.get("units", "unknown"))
