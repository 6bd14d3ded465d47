"""``lmap extend OUT WALK [...] -o NEW_OUT``: an earlier build with more walks, into a new folder.

The earlier build is read, never written: its options (SfM, detector, landmarks: the new walks get the same, so
that their features match and their landmarks are judged alike), its walks (each walk's own steps are reused from
it, not run again) and its map-frame model and database (the anchor of the join: re-adjusted with the new walks,
never rebuilt, its frame kept). Its landmark ids carry over to the new map.
"""

from __future__ import annotations

import json
import os
import types
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path

from export.buildfiles import NotABuildError, read_manifest
from export.errors import MapFileError
from export.topomap import validate_map
from mapper import sfm
from mapper.bags import TimeRange
from mapper.build import DATABASE, WALKS_DIR, BuildOptions, WalkSpec
from mapper.errors import InputError
from mapper.site_steps import SITE_DATABASE, SITE_DIR, EarlierSite
from mapper.traversal import FrameRange

# Forward references in the options' annotations, for typing.get_type_hints.
_NAMES = {"TimeRange": TimeRange, "FrameRange": FrameRange, "sfm": sfm}


def rebuild_hint(out: Path, why: str) -> InputError:
    return InputError(f"{out} cannot be extended: {why}; build it again with `lmap build` (this lmap), then extend "
                      "that build")


def load_earlier(out: str | os.PathLike) -> tuple[EarlierSite, BuildOptions, list[WalkSpec]]:
    """The earlier build ``out`` as the anchor of an extend: (its site part, its options, its walks)."""
    out = Path(os.path.abspath(out))
    try:
        manifest = read_manifest(out)
    except NotABuildError as error:
        raise InputError(str(error)) from None
    if manifest.get("status") in ("failed", "running"):
        raise InputError(f"{out} is an unfinished build (status {manifest['status']}); finish it first")
    if not isinstance(manifest.get("steps"), list) or not manifest.get("build_id"):
        raise rebuild_hint(out, "it was made before builds kept their steps (no \"steps\" in its manifest.json)")
    if not (out / "sparse").is_dir() or not (out / "map.lmap").is_file():
        raise rebuild_hint(out, "its sparse/ model or map.lmap is missing")
    try:
        validate_map(out / "map.lmap")  # checked now, not after the new walks' work
    except MapFileError as error:
        raise rebuild_hint(out, f"its map.lmap is damaged ({error})") from None
    try:
        options = options_from_dict(BuildOptions, manifest.get("options") or {})
    except (TypeError, ValueError, KeyError, InputError) as error:
        raise rebuild_hint(out, f"its manifest's options are not this lmap's ({error})") from None
    if "frame_matching" not in (manifest.get("options") or {}).get("sfm", {}):
        # A build from before the option matched its frames by SIFT (not today's default): so its walks' steps are
        # reused and the new walks are built alike.
        options.sfm.frame_matching = "sift"
    if "init_calibrated_only" not in (manifest.get("options") or {}).get("sfm", {}):
        # Likewise a build from before that rule started fragments from any verified pair, as it did then.
        options.sfm.init_calibrated_only = False
    try:
        options.changes.validate()  # now, naming the manifest, not as if the user had given them
    except ValueError as error:
        raise rebuild_hint(out, f"its manifest's change options are out of range ({error})") from None
    specs, joined = earlier_walks(out, manifest, options)
    if len(specs) == 1:
        label = specs[0].label
        database, prefix = out / WALKS_DIR / label / DATABASE, f"{label}/"
    else:
        database, prefix = out / SITE_DIR / SITE_DATABASE, None
    if not database.is_file():
        raise rebuild_hint(out, f"its database {database.relative_to(out)} is missing")
    digests = {w.get("label"): w.get("sha256") for w in manifest["walks"]} if isinstance(manifest["walks"], list) \
        else {specs[0].label: (manifest.get("input") or {}).get("sha256")}
    earlier = EarlierSite(out=out, build_id=str(manifest["build_id"]), model=out / "sparse", database=database,
                          prefix=prefix, joined_labels=joined, metric=manifest.get("units") == "metres",
                          map_path=out / "map.lmap",
                          frame_digests={k: v for k, v in digests.items() if isinstance(v, str)})
    # The input options are each walk's own now (WalkSpec); the build's stay for what the new walks do not say.
    options.align_to = options.align_to_topic = options.camera_mount = None
    options.calibration = options.camera = None
    return earlier, options, specs


def earlier_walks(out: Path, manifest: dict, options: BuildOptions) -> tuple[list[WalkSpec], list[str]]:
    """The earlier build's walks as specs (what ``lmap build`` was given for each) and the labels its model joined."""
    walks = manifest.get("walks")
    if isinstance(walks, dict):  # one-walk builds before the walks list: the build's options are the walk's
        if len(walks) != 1:
            raise rebuild_hint(out, "its manifest's walks are not readable")
        (label,) = walks
        source = (manifest.get("input") or {}).get("source")
        if not isinstance(source, str):
            raise rebuild_hint(out, "its manifest names no input")
        checked_walk_folder(out, label)
        return [WalkSpec(label=label, path=source, traversal=options.traversal, calibration=options.calibration,
                         camera=options.camera, align_to=options.align_to)], [label]
    if not isinstance(walks, list) or not walks or not all(isinstance(w, dict) for w in walks):
        raise rebuild_hint(out, "its manifest's walks are not readable")
    specs, joined = [], []
    for entry in walks:
        given = entry.get("input")
        if not isinstance(given, dict):
            raise rebuild_hint(out, f"its manifest does not say how walk {entry.get('label')} was given")
        try:
            spec = options_from_dict(WalkSpec, given)
        except (TypeError, ValueError, KeyError, InputError) as error:
            raise rebuild_hint(out, f"walk {entry.get('label')}: {error}") from None
        checked_walk_folder(out, spec.label)
        specs.append(spec)
        if entry.get("component") == 0:
            joined.append(spec.label)
    if not joined:
        raise rebuild_hint(out, "its manifest says no walk is in its model")
    return specs, sorted(joined)


def checked_walk_folder(out: Path, label: object) -> None:
    """A walk label from OUT's manifest names one of OUT's own walk folders: a usable label (no '/', no '..': it
    names the new build's folders too) and a real folder, not a link."""
    from mapper.walks import validate_label

    try:
        validate_label(label, "its manifest's walk")
    except InputError as error:
        raise rebuild_hint(out, str(error)) from None
    folder = out / WALKS_DIR / str(label)
    if folder.is_symlink() or not folder.is_dir():
        raise rebuild_hint(out, f"its walk folder walks/{label}/ is missing or not a folder of its own")


def options_from_dict(cls, data: dict):
    """A dataclass (nested options) from its ``asdict`` form as a manifest holds it; fields it lacks keep their
    defaults (an older manifest), unknown ones are refused (a newer lmap's build)."""
    if not isinstance(data, dict):
        raise TypeError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls, localns=_NAMES)
    known = {f.name for f in fields(cls) if f.init}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no option {', '.join(unknown)}")
    return cls(**{name: _value(hints[name], value, name) for name, value in data.items()})


def json_text(value) -> str:
    return json.dumps(value)[:40]


def _value(hint, value, name: str):
    if hint is FrameRange:
        return FrameRange.parse(value) if isinstance(value, str) else FrameRange(**value)
    if hint in (int, float, str, bool):  # a manifest's scalar must be what the option is (a damaged one: refused)
        numeric = hint in (int, float) and isinstance(value, (int, float)) and not isinstance(value, bool)
        if not (isinstance(value, hint) or (hint is float and numeric)) or (hint is int and isinstance(value, bool)):
            raise TypeError(f"option {name} must be {hint.__name__}, not {json_text(value)}")
        return value
    if is_dataclass(hint):
        return options_from_dict(hint, value)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        for arg in args:
            if is_dataclass(arg) and isinstance(value, dict):
                return options_from_dict(arg, value)
            if arg is FrameRange:
                return _value(arg, value, name)
        if len(args) == 1:
            return _value(args[0], value, name)
        return value
    if origin is tuple:
        return tuple(value)
    return value

