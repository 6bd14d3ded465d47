"""Keyframes chosen by the live tracker (the paper's FAST + LK tracker, which runs on every frame anyway).

SfM runs on the keyframes only; every other frame is registered afterwards against their model
(:func:`mapper.sfm.register_frames`). The rule, walking the frames in recording order with the last keyframe K:

* a frame becomes a keyframe when the share of K's tracked points still tracked in it (same track id) drops
  below ``min_survival`` -- the view has changed enough that SfM needs a new anchor;
* or when the median pixel displacement of those surviving points since K exceeds ``max_parallax_px`` --
  enough motion for triangulation, before matching across the gap gets hard;
* or when ``max_gap`` frames have passed since K -- a bound for a still camera or a tracker that keeps its points;
* the first and the last frame are always keyframes;
* a walk shorter than ``min_walk_frames`` (or ``enabled`` off) is mapped on every frame.

The rule is never "every N-th frame": a still camera gives few keyframes, a fast pan many. The selection says why
each keyframe was chosen and how the gaps between keyframes are distributed (for the manifest and the report).
``docs/sfm.md`` ("Keyframes") documents the rule and the measurements behind the defaults.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from landmarks.tracker import TrackedPoints
from mapper.errors import InputError

FIRST, LAST, SURVIVAL, PARALLAX, MAX_GAP = "first", "last", "survival", "parallax", "max_gap"
EVERY_FRAME = "every_frame"  # keyframe selection off, or a walk shorter than min_walk_frames
REASONS = (FIRST, LAST, SURVIVAL, PARALLAX, MAX_GAP, EVERY_FRAME)


@dataclass(kw_only=True)
class KeyframeOptions:
    """When the tracker's points say that a frame is a new keyframe. Defaults measured on hololens-000 (540x360,
    ~8 cm and a few degrees between frames) and kitti00 (1241x376, ~0.8 m between frames): docs/sfm.md."""

    enabled: bool = True  # False: every frame is a keyframe (SfM on every frame, nothing to register afterwards)
    # Share of the last keyframe's points still tracked under which a frame becomes a keyframe. The tracker re-runs
    # FAST every 5th frame and keeps ids only for corners found again within 1 px, so survival falls in steps.
    min_survival: float = 0.2
    max_parallax_px: float = 60.0  # median displacement (pixels) of the surviving points; 0 or less turns it off
    # At most this many frames from one keyframe to the next (1 = every frame). On a forward drive the tracker's
    # points barely move near the vanishing point, so the gap is what bounds it: kitti00 ATE 0.647 m at 8, 0.625 m
    # at 5, 0.580 m at 3 (all frames: 0.51 m); hololens-000 0.045 m at 8, 0.047 m at 3.
    max_gap: int = 3
    min_tracked_points: int = 20  # fewer surviving points than this counts as survival 0 (the tracker lost the view)
    # Walks shorter than this are mapped on every frame: keyframes save little there, and SfM needs views enough to
    # grow a fragment (a 16-frame straight corridor gave 3 keyframes, under a fragment's 4 frames). 0 = always select.
    min_walk_frames: int = 32

    def validate(self) -> None:
        problems = [text for ok, text in (
            (0.0 <= self.min_survival <= 1.0, f"min_survival must lie in 0..1, got {self.min_survival}"),
            (self.max_gap >= 1, f"max_gap must be 1 or more, got {self.max_gap}"),
            (self.min_tracked_points >= 0, f"min_tracked_points must be 0 or more, got {self.min_tracked_points}"),
            (self.min_walk_frames >= 0, f"min_walk_frames must be 0 or more, got {self.min_walk_frames}"),
        ) if not ok]
        if problems:
            raise InputError("keyframe options: " + "; ".join(problems))


@dataclass
class KeyframeChoice:
    """One keyframe and why it was chosen (figures measured against the previous keyframe)."""

    name: str
    index: int  # recording position
    reasons: list[str]  # of REASONS, every one that held
    survival: float | None  # share of the previous keyframe's points still tracked here (None: the first frame)
    parallax_px: float | None  # their median displacement since the previous keyframe (None: no point survived)
    gap: int  # frames since the previous keyframe (0 for the first)


@dataclass
class KeyframeSelection:
    """The keyframes of a walk, in recording order, with why and how far apart."""

    num_frames: int
    choices: list[KeyframeChoice] = field(default_factory=list)
    options: KeyframeOptions = field(default_factory=KeyframeOptions)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.choices]

    @property
    def gaps(self) -> list[int]:
        return [c.gap for c in self.choices[1:]]

    def gap_distribution(self) -> dict:
        """min / median / max of the gaps between consecutive keyframes and their histogram (gap -> count)."""
        gaps = self.gaps
        if not gaps:
            return {"min": 0, "median": 0.0, "max": 0, "histogram": {}}
        return {"min": int(min(gaps)), "median": float(np.median(gaps)), "max": int(max(gaps)),
                "histogram": {str(g): n for g, n in sorted(Counter(gaps).items())}}

    def reason_counts(self) -> dict[str, int]:
        """How many keyframes each reason chose (a keyframe may have several)."""
        counts = Counter(r for c in self.choices for r in c.reasons)
        return {r: counts.get(r, 0) for r in REASONS}

    def to_dict(self) -> dict:
        return {"frames": self.num_frames, "keyframes": len(self.choices), "names": self.names,
                "reasons": self.reason_counts(), "gaps": self.gap_distribution(),
                "choices": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(c).items()
                             if k != "name"} | {"name": c.name} for c in self.choices],
                "options": asdict(self.options)}

    def describe(self) -> str:
        gaps = self.gap_distribution()
        reasons = ", ".join(f"{r} {n}" for r, n in self.reason_counts().items() if n)
        return (f"{len(self.choices)} keyframes of {self.num_frames} frames (gaps {gaps['min']}/{gaps['median']:g}/"
                f"{gaps['max']} min/median/max; {reasons})")


def _survival_and_parallax(reference: TrackedPoints, current: TrackedPoints,
                           min_points: int) -> tuple[float, float | None]:
    """Share of ``reference``'s points tracked in ``current`` and their median displacement (pixels)."""
    if len(reference) == 0:
        return 0.0, None
    common, in_reference, in_current = np.intersect1d(reference.ids, current.ids, assume_unique=True,
                                                      return_indices=True)
    if len(common) == 0:
        return 0.0, None
    displacement = np.linalg.norm(current.xy[in_current].astype(np.float64)
                                  - reference.xy[in_reference].astype(np.float64), axis=1)
    survival = len(common) / len(reference) if len(common) >= min_points else 0.0
    return survival, float(np.median(displacement))


def select_keyframes(names: list[str], tracks: dict[str, TrackedPoints],
                     options: KeyframeOptions | None = None) -> KeyframeSelection:
    """The keyframes of the walk ``names`` (recording order) from the tracker's points of each frame (``tracks``:
    frame name -> :class:`TrackedPoints`, as :func:`mapper.detect.read_tracks` gives). The rule is the module's."""
    options = options or KeyframeOptions()
    options.validate()
    missing = [n for n in names if n not in tracks]
    if missing:
        raise InputError(f"keyframes: {len(missing)} of {len(names)} frames have no tracked points (first: "
                         f"{missing[0]}); the tracks must come from the detector run on these same frames")
    selection = KeyframeSelection(num_frames=len(names), options=options)
    if not names:
        return selection
    selection.choices.append(KeyframeChoice(names[0], 0, [FIRST], None, None, 0))
    last_index = 0
    every_frame = not options.enabled or len(names) < options.min_walk_frames
    for i in range(1, len(names)):
        reference, current = tracks[names[last_index]], tracks[names[i]]
        gap = i - last_index
        survival, parallax = _survival_and_parallax(reference, current, options.min_tracked_points)
        if every_frame:
            reasons = [EVERY_FRAME]
        else:
            reasons = []
            if survival < options.min_survival:
                reasons.append(SURVIVAL)
            if options.max_parallax_px > 0 and parallax is not None and parallax > options.max_parallax_px:
                reasons.append(PARALLAX)
            if gap >= options.max_gap:
                reasons.append(MAX_GAP)
        if i == len(names) - 1:
            reasons.append(LAST)
        if reasons:
            selection.choices.append(KeyframeChoice(names[i], i, reasons, survival, parallax, gap))
            last_index = i
    return selection
