"""What SfM hands on: fragments, the report of a walk's SfM and the frames it could not register."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import pycolmap

from mapper.errors import ReconstructionError
from mapper.inputs import natural_key
from mapper.traversal import longest_missing_run



@dataclass
class Fragment:
    """One incrementally mapped piece of the walk."""

    reconstruction: pycolmap.Reconstruction
    initial_pair: tuple[str, str]
    names: set[str]

    @property
    def first_last(self) -> tuple[str, str]:
        ordered = sorted(self.names, key=natural_key)  # recording order, as the traversal lists frames
        return ordered[0], ordered[-1]


@dataclass
class UnregisteredFrame:
    """A frame the map does not hold, and the numbers that say why."""

    name: str
    features: int
    verified_pairs: int  # verified pairs with any frame
    best_inliers: int  # most inlier matches with a registered frame
    reason: str


@dataclass
class SfmReport:
    """What SfM did, for the manifest, the console and the report."""

    num_frames: int
    registered: int = 0
    fragments: list[dict] = field(default_factory=list)
    bridges: list[dict] = field(default_factory=list)
    unregistered: list[UnregisteredFrame] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    mean_reprojection_error_px: float = float("nan")
    num_points: int = 0
    mean_track_length: float = 0.0
    # Set when lmap's initial-pair rule started nothing and plain pycolmap's incremental mapping started the map:
    # its limits, the models it made (frames, points, initial pair, median triangulation angle at their points),
    # "frames" in them, "message" (the warning) and "diagnosis" (why lmap's rule refused).
    fallback: dict | None = None

    def to_dict(self) -> dict:
        data = asdict(self)
        data["unregistered"] = [asdict(u) for u in self.unregistered]
        return data

    def longest_gap(self, names: list[str]) -> int:
        return longest_missing_run(names, {u.name for u in self.unregistered})


class InitialisationError(ReconstructionError):
    """No pair of frames could start a reconstruction. ``diagnosis`` (a dict for the manifest and the report)
    holds every figure of the message, each with the pair it belongs to."""

    def __init__(self, message: str, diagnosis: dict) -> None:
        super().__init__(message)
        self.diagnosis = diagnosis
