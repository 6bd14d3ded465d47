"""The options a map was built with (map file 1.3+, table ``build_options``), as the localizer repeats them.

A query must be seen the way the map's frames were: the same live detector (its boxes vote for landmarks), SIFT
with the same contrast threshold, and the paper's patch test (3.2) with the thresholds and NCC size the build
combined views with. ``query_options_from_map`` takes them from the map:

- the detector: the map's ``detector`` section, unless the caller gives ``detector_options``;
- ``LocalizeOptions.sift_peak_threshold``, ``patch_histogram_min``, ``patch_ncc_min``, ``patch_ncc_size``: the
  map's value, unless the caller's options set the field to something other than its default (an explicit
  override wins);
- ``LocalizeOptions.max_features``: at most the map's ``max_num_features`` (a query has no use for more features
  than the map's frames had; a localizer may take fewer, for speed);
- ``use_map=False``: everything exactly as given.

A map that records none of them (written before schema 1.3) or only some falls back to lmap's defaults for what it
lacks, with one warning line.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

from landmarks.options import DetectorOptions
from mapper.console import warn
from mapper.errors import InputError

Options = TypeVar("Options")

# LocalizeOptions field -> (section, option) of the map's build_options that it repeats.
REPEATED_OPTIONS: dict[str, tuple[str, str]] = {
    "sift_peak_threshold": ("features", "sift_peak_threshold"),
    "patch_histogram_min": ("patches", "patch_histogram_min"),
    "patch_ncc_min": ("patches", "patch_ncc_min"),
    "patch_ncc_size": ("patches", "patch_ncc_size"),
}
FEATURE_CAP = ("features", "max_num_features")  # caps LocalizeOptions.max_features
SECTIONS_USED = ("detector", "features", "patches")


def detector_options_from_map(build_options: dict) -> DetectorOptions | None:
    """The map's recorded detector as DetectorOptions (options it does not record keep their defaults; names this
    lmap does not know, from a newer build, are ignored), or None when the map records no detector."""
    recorded = build_options.get("detector")
    if not recorded:
        return None
    known = {f.name for f in dataclasses.fields(DetectorOptions)}
    try:
        detector = DetectorOptions(**{k: v for k, v in recorded.items() if k in known})
        detector.validate()
    except (TypeError, ValueError) as error:  # a map made in memory: the file's rule `options` checks read ones
        raise InputError(f"the map's recorded detector options are not usable: {error}") from None
    return detector


def query_options_from_map(build_options: dict, options: Options, detector_options: DetectorOptions | None = None,
                           use_map: bool = True) -> tuple[Options, DetectorOptions]:
    """(LocalizeOptions, DetectorOptions) for queries against a map that recorded ``build_options`` (see the module
    docstring for what wins). Warns once when the map lacks a section the localizer would take from it."""
    if not use_map:
        return options, detector_options or DetectorOptions()
    defaults = type(options)()
    changes = {}
    for field_name, (section, name) in REPEATED_OPTIONS.items():
        recorded = build_options.get(section, {})
        if name in recorded and getattr(options, field_name) == getattr(defaults, field_name):
            changes[field_name] = recorded[name]
    cap = build_options.get(FEATURE_CAP[0], {}).get(FEATURE_CAP[1])
    if isinstance(cap, int) and not isinstance(cap, bool) and cap < options.max_features:
        changes["max_features"] = cap
    missing = [s for s in SECTIONS_USED if not build_options.get(s) and not (s == "detector" and detector_options)]
    if missing:
        what = ("no build options (a map file before schema 1.3)" if not build_options
                else f"no {', '.join(missing)} options")
        warn(f"the map records {what}: the localizer uses lmap's default {', '.join(missing)} options, which may "
             "differ from those the map was built with; rebuild the map to record them")
    if detector_options is None:
        detector_options = detector_options_from_map(build_options) or DetectorOptions()
    return dataclasses.replace(options, **changes), detector_options
