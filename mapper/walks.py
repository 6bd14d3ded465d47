"""What a walk is as input to a site build: its traversal, its camera, its pose priors and its label.

* Labels (:func:`unique_labels`, :func:`walk_labels`, :func:`validate_label`): a walk's folder under
  ``OUT/walks/`` and the prefix of its frames' names; letters, digits, ``.``, ``_``, ``-`` only (never ``/``, never a
  space), unique across the build and every later extend.
* Site names (:func:`site_name`, :func:`split_site_name`, :func:`site_frame_names`): one walk keeps bare frame names;
  two or more name every frame ``LABEL/IMAGE``.
* The site file (``--site site.yaml``, ``docs/site-file.md``): :func:`read_site_file`; :func:`walk_inputs` is what
  the CLI calls with its WALK arguments or its ``--site`` file.
* Pose priors in either form (:func:`site_priors`, :func:`walk_priors`, :func:`priors_of_walk`): a prior named ``LABEL/IMAGE`` is that walk's
  frame; a bare ``IMAGE`` applies to every walk that has a frame of that name.

This module never imports pycolmap at import time (``mapper.build`` imports it, and ``walk_label`` lives there).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapper.errors import InputError
from mapper.inputs import read_text_input, require_regular_file
from mapper.poses import by_frame_name, check_prior_spread, read_pose_file

MAX_LABEL_LENGTH = 64  # as mapper.build.walk_label: a folder name that every file system holds
LABEL_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # no '/', no space, no leading '.' or '-' (., .., -x)
MAX_SITE_FILE_BYTES = 1024 * 1024  # a site file lists walks: 1 MB is thousands of them; more is the wrong file
WALK_KEYS = ("path", "label", "calibration", "camera", "align_to", "topic")
SITE_KEYS = ("walks", "calibration", "camera", "align_to")
PATH_KEYS = ("path", "calibration", "align_to")  # resolved against the site file's folder


@dataclass(kw_only=True)
class WalkInput:
    """One walk of a site build, as the command line or a site file gives it."""

    path: Path  # the traversal: an image folder, a video, a frame list, a ROS bag
    label: str | None = None  # its name in the site (None: from the path, made unique by walk_labels)
    calibration: Path | None = None  # calibration file of its camera (None: camera, else the build's default)
    camera: str | None = None  # "MODEL W H p1,p2,..." (None: calibration, else the build's default)
    align_to: Path | None = None  # pose priors (NAME + 16 numbers) for this walk's frames (None: none)
    topic: str | None = None  # a bag's image topic (None: the bag's only one)


# -- labels

def unique_labels(paths: list, taken: Iterable[str] = ()) -> list[str]:
    """Each path's ``walk_label``, made unique across ``paths`` and ``taken`` (the labels of the walks already in
    the build being extended): the first path of a name keeps it, a repeat gets ``-2``, ``-3``, ... Repeats are
    numbered in the order of their absolute paths, not the order given, so that ``build a/x b/x`` and
    ``build b/x a/x`` give each folder the same label."""
    from mapper.build import walk_label

    used = set(taken)
    bases = [walk_label(p) for p in paths]
    labels: list[str | None] = [None] * len(paths)
    order = sorted(range(len(paths)), key=lambda i: (os.path.abspath(paths[i]), i))
    for i in order:  # a path keeps its own name when no other path or earlier walk holds it
        if bases[i] not in used:
            labels[i] = bases[i]
            used.add(bases[i])
    reserved = set(bases)  # a repeat's -N never takes another path's own name (x, x, x-2 -> x, x-3, x-2)
    for i in order:
        if labels[i] is None:
            labels[i] = _numbered(bases[i], used | reserved)
            used.add(labels[i])
    return labels


def _numbered(base: str, used: set[str]) -> str:
    number = 2
    while True:
        suffix = f"-{number}"
        candidate = base[:MAX_LABEL_LENGTH - len(suffix)] + suffix
        if candidate not in used:
            return candidate
        number += 1


def validate_label(text, where: str = "label") -> str:
    """``text`` when it is a usable walk label, else an InputError naming ``where`` (e.g. the site file's walk)."""
    if not isinstance(text, str):
        raise InputError(f"{where}: label must be text, got {_show(text)}; quote it (label: \"{text}\")")
    if len(text) > MAX_LABEL_LENGTH or not LABEL_PATTERN.fullmatch(text):
        suggestion = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._-")[:MAX_LABEL_LENGTH] or "walk"
        raise InputError(f"{where}: label {text!r:.80} is not a walk label: at most {MAX_LABEL_LENGTH} letters, "
                         "digits, '.', '_' or '-', starting with a letter or digit (no '/', no spaces: it names the "
                         f"walk's folder and prefixes its frames' names), e.g. {suggestion!r}")
    return text


def walk_labels(walks: list[WalkInput], taken: Iterable[str] = ()) -> list[str]:
    """Every walk's label: its own (checked; it must be unique and not one of ``taken``), else from its path,
    made unique against all the others (:func:`unique_labels`)."""
    taken = set(taken)
    own: dict[str, int] = {}
    for number, walk in enumerate(walks, 1):
        if walk.label is None:
            continue
        label = validate_label(walk.label, f"walk {number} ({walk.path})")
        if label in taken:
            raise InputError(f"walk {number} ({walk.path}): label {label!r} is already a walk of the build being "
                             "extended; give the new walk another label")
        if label in own:
            raise InputError(f"walks {own[label]} and {number} both have the label {label!r}; labels name each "
                             "walk's frames and folder, so each must be unique")
        own[label] = number
    unlabelled = [i for i, walk in enumerate(walks) if walk.label is None]
    made = unique_labels([walks[i].path for i in unlabelled], taken | set(own))
    labels = [walk.label for walk in walks]
    for i, label in zip(unlabelled, made):
        labels[i] = label
    seen: dict[str, str] = {label.casefold(): label for label in taken}
    for label in labels:  # walks/LABEL/ folders: one folder on a case-insensitive file system (macOS, Windows)
        other = seen.setdefault(label.casefold(), label)
        if other != label:
            raise InputError(f"walk labels {other!r} and {label!r} differ only in case: they would share one folder "
                             "on a case-insensitive file system; give the walks distinct labels (a site file's "
                             "'label:')")
    return labels


# -- site names

def site_name(label: str, name: str) -> str:
    """A frame's name in a site of several walks: ``LABEL/NAME``."""
    return f"{label}/{name}"


def split_site_name(name: str, labels: Iterable[str] | None = None) -> tuple[str | None, str]:
    """``(label, bare name)`` of ``LABEL/IMAGE``; ``(None, name)`` for a bare name. With ``labels``, only a first
    component that is one of them is a label (a single walk's list file may name frames ``rgb/0001.png``)."""
    if "/" not in name:
        return None, name
    label, bare = name.split("/", 1)
    if labels is not None and label not in set(labels):
        return None, name
    return label, bare


def site_frame_names(names_by_label: dict[str, list[str]]) -> list[str]:
    """Every frame's name in the site, walk by walk: bare for one walk, ``LABEL/IMAGE`` for two or more."""
    if len(names_by_label) == 1:
        return list(next(iter(names_by_label.values())))
    return [site_name(label, name) for label, names in names_by_label.items() for name in names]


# -- the site file

def read_site_file(path: str | Path) -> list[WalkInput]:
    """The walks of a site file (``docs/site-file.md``): a mapping with ``walks:`` (a list of walks, each a mapping
    with ``path`` and optionally ``label``, ``calibration``, ``camera``, ``align_to``, ``topic``; or a path alone)
    and optional defaults ``calibration``, ``camera``, ``align_to`` for the walks without their own. Relative paths
    are resolved against the site file's folder. Every problem is one InputError that names the file and the
    walk."""
    return _read_site(path)[0]


def _read_site(path: str | Path) -> tuple[list[WalkInput], bool]:
    """The site file's walks and whether its top level gives a default camera."""
    import yaml

    path = Path(path)
    require_regular_file(path, "site file")
    size = path.stat().st_size
    if size > MAX_SITE_FILE_BYTES:
        raise InputError(f"site file {path} is {size / 1e6:.1f} MB, too large for a site file (limit 1 MB: it lists "
                         "walks, not their frames); is this the right file?")
    text = read_text_input(path, "site file")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise InputError(f"site file {where}: not YAML ({problem}); a site file is a YAML mapping with a "
                         "'walks:' list (docs/site-file.md)") from None
    if not isinstance(data, dict):
        raise InputError(f"site file {path}: expected a YAML mapping with a 'walks:' list, got "
                         f"{_kind(data)} (docs/site-file.md has an example)")
    unknown = [str(k) for k in data if k not in SITE_KEYS]
    if unknown:
        raise InputError(f"site file {path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                         f"(the top level takes {', '.join(SITE_KEYS)})")
    if "walks" not in data:
        raise InputError(f"site file {path}: no 'walks:' list; list each walk's traversal under it")
    entries = data["walks"]
    if not isinstance(entries, list) or not entries:
        got = "an empty list" if isinstance(entries, list) else _kind(entries)
        raise InputError(f"site file {path}: 'walks' must be a list of at least one walk, got {got}")
    base = Path(os.path.abspath(path.parent))  # absolute: the manifest keeps the walks' paths for a later extend
    defaults = {key: _value(data, key, f"site file {path}", base) for key in ("calibration", "camera", "align_to")}
    if defaults["calibration"] is not None and defaults["camera"] is not None:
        raise InputError(f"site file {path}: the top level gives both 'calibration' and 'camera'; give one default "
                         "camera")
    walks = []
    for number, entry in enumerate(entries, 1):
        where = f"site file {path}: walk {number}"
        if isinstance(entry, str):
            entry = {"path": entry}
        if not isinstance(entry, dict):
            raise InputError(f"{where}: a walk is a mapping (path: ..., label: ...) or a path, got {_kind(entry)}")
        unknown = [str(k) for k in entry if k not in WALK_KEYS]
        if unknown:
            raise InputError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} (a walk "
                             f"takes {', '.join(WALK_KEYS)})")
        if "path" not in entry:
            raise InputError(f"{where}: no 'path' (the walk's traversal: an image folder, a video, a frame list or "
                             "a bag)")
        values = {key: _value(entry, key, where, base) for key in WALK_KEYS}
        where = f"{where} ({values['path']})"
        if not values["path"].exists():
            raise InputError(f"{where}: the traversal does not exist (relative paths are resolved against the site "
                             f"file's folder {base})")
        if values["calibration"] is not None and values["camera"] is not None:
            raise InputError(f"{where}: give 'calibration' or 'camera', not both")
        if values["label"] is not None:
            validate_label(values["label"], where)
        if values["calibration"] is None and values["camera"] is None:
            values["calibration"], values["camera"] = defaults["calibration"], defaults["camera"]
        if values["align_to"] is None:
            values["align_to"] = defaults["align_to"]
        walks.append(WalkInput(**values))
    _refuse_repeats(walks, f"site file {path}")
    labelled: dict[str, int] = {}
    for number, walk in enumerate(walks, 1):
        if walk.label is not None and walk.label in labelled:
            raise InputError(f"site file {path}: walks {labelled[walk.label]} and {number} both have the label "
                             f"{walk.label!r}; labels name each walk's frames and folder, so each must be unique")
        labelled.setdefault(walk.label, number)
    return walks, defaults["calibration"] is not None or defaults["camera"] is not None


def _value(entry: dict, key: str, where: str, base: Path):
    """One key's value: text, a path resolved against ``base`` for the path keys; None when absent."""
    if key not in entry:
        return None
    value = entry[key]
    if key == "label" and value is not None:
        return value  # checked by validate_label, which says what a label may hold
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{where}: '{key}' must be {'a path' if key in PATH_KEYS else 'text'}, got "
                         f"{_show(value)}; give a value or leave the key out")
    if key in PATH_KEYS:
        resolved = Path(os.path.expanduser(value))
        resolved = resolved if resolved.is_absolute() else base / resolved
        if key != "path" and not resolved.exists():
            raise InputError(f"{where}: {key} {resolved} does not exist (relative paths are resolved against the "
                             f"site file's folder {base})")
        return resolved
    return value


def _refuse_repeats(walks: list[WalkInput], where: str) -> None:
    """The same traversal (and topic) twice would put every frame in the map twice: refused, naming both."""
    refuse_repeats([(walk.path, walk.topic) for walk in walks], where)


def refuse_repeats(walks: list[tuple], where: str, held: list[tuple] = ()) -> None:
    """``walks``: (traversal path, topic) each; the same traversal and topic twice, or one of ``held`` ((path,
    topic, label) of the walks an extended build already has), would put every frame in the map twice: refused."""
    earlier = {(os.path.realpath(path), topic): label for path, topic, label in held}
    seen: dict[tuple[str, str | None], int] = {}
    for number, (path, topic) in enumerate(walks, 1):
        key = (os.path.realpath(path), topic)
        shown = f"{path}{f' (topic {topic})' if topic else ''}"
        if key in earlier:
            raise InputError(f"{shown} is already walk {earlier[key]} of the earlier build; give only new walks")
        if key in seen:
            raise InputError(f"{where}: walks {seen[key]} and {number} are the same traversal {shown}; give each "
                             "walk once")
        seen[key] = number


def walk_inputs(paths: list, calibration: str | Path | None = None, camera: str | None = None,
                align_to: str | Path | None = None, site_file: str | Path | None = None) -> list[WalkInput]:
    """The walks of a build or an extend: the WALK arguments with the one ``--calibration``/``--camera`` and
    ``--align-to`` for all, or a ``--site`` file, where those options are the defaults of the walks that give none
    of their own (the site file's own top-level defaults and the command line's cannot both be given)."""
    paths = list(paths or ())
    if site_file is not None and paths:
        raise InputError("give the walks as arguments or in a --site file, not both (the site file lists every "
                         "walk's traversal under 'walks:')")
    if calibration is not None and camera is not None:
        raise InputError("give --calibration or --camera, not both")
    if site_file is None:
        if not paths:
            raise InputError("no walk given: name at least one traversal (an image folder, a video, a frame list, "
                             "a bag) or a --site file")
        walks = [WalkInput(path=Path(p), calibration=None if calibration is None else Path(calibration),
                           camera=camera, align_to=None if align_to is None else Path(align_to)) for p in paths]
        _refuse_repeats(walks, "the walks given")
        return walks
    walks, has_default_camera = _read_site(site_file)
    if calibration is not None or camera is not None:
        option = "--calibration" if calibration is not None else "--camera"
        if has_default_camera:
            raise InputError(f"{option} and the site file {site_file}'s own default camera are both given; give "
                             "the default in one place")
        for walk in walks:
            if walk.calibration is None and walk.camera is None:
                walk.calibration = None if calibration is None else Path(calibration)
                walk.camera = camera
    if align_to is not None:
        for walk in walks:
            if walk.align_to is None:
                walk.align_to = Path(align_to)
    return walks


# -- pose priors

def _priors_of_walks(priors: dict[str, np.ndarray], names_by_label: dict[str, list[str]]
                     ) -> dict[str, dict[str, np.ndarray]]:
    """label -> {frame name: prior}: ``LABEL/IMAGE`` for that walk's frame first, then a bare name for every walk
    with a frame of that name (exact, else the file name alone as ``mapper.poses.by_frame_name``). A name with a
    '/' that is not one of the walks' (``C/00003.jpg`` with walks A and B) is matched exactly only: by its file name
    alone it would give another walk's pose to a frame that merely shares the file name."""
    labels = set(names_by_label)
    labelled: dict[str, dict[str, np.ndarray]] = {label: {} for label in labels}
    bare: dict[str, np.ndarray] = {}
    exact_only: dict[str, np.ndarray] = {}
    for key, pose in priors.items():
        label, name = split_site_name(key, labels)
        if label is not None:
            labelled[label][name] = pose
        elif "/" in key:
            exact_only[key] = pose
        else:
            bare[key] = pose
    matched = {}
    for label, names in names_by_label.items():
        own = {n: labelled[label][n] for n in names if n in labelled[label]}
        own.update({n: exact_only[n] for n in names if n not in own and n in exact_only})
        rest = [n for n in names if n not in own]
        found = {**by_frame_name(bare, rest), **own} if bare and rest else own
        matched[label] = {n: found[n] for n in names if n in found}  # in the walk's frame order
    return matched


def priors_of_walk(priors: dict[str, np.ndarray], label: str, names: list[str]) -> dict[str, np.ndarray]:
    """One walk's priors, keyed by its bare frame names, from a file that may name the frames of several walks:
    ``LABEL/IMAGE`` of this walk first, then bare names (exact, else by file name alone); another walk's
    ``OTHER/IMAGE`` never (unlike ``match_priors``' file-name fallback, which would give this walk's ``IMAGE`` the
    other walk's pose). No checks: :func:`site_priors` checks the site's priors as a whole."""
    return _priors_of_walks(priors, {label: list(names)})[label]


def site_priors(priors: dict[str, np.ndarray], names_by_label: dict[str, list[str]],
                source: str = "--align-to") -> dict[str, np.ndarray]:
    """The priors keyed by the site's frame names: one walk, its bare names exactly as ``match_priors`` gives them;
    several, ``LABEL/IMAGE`` (a prior named ``LABEL/IMAGE`` is that walk's frame; a bare one is every walk's frame
    of that name). Checked before any work: at least 3 frames in all with a prior, their centres spanning a plane;
    a warning names each walk without any prior and counts the frames without one."""
    if len(names_by_label) == 1:
        from mapper.poses import match_priors

        return match_priors(priors, next(iter(names_by_label.values())), source)
    return _checked_site_priors({label: (priors, source) for label in names_by_label}, names_by_label)


def walk_priors(walks: list[WalkInput], labels: list[str], names_by_label: dict[str, list[str]]
                ) -> dict[str, np.ndarray] | None:
    """The priors of a build's walks from each walk's ``align_to`` file (a file shared by several walks is read
    once), keyed by the site's frame names as :func:`site_priors`; None when no walk has one."""
    files: dict[str, dict[str, np.ndarray]] = {}
    per_walk: dict[str, tuple[dict[str, np.ndarray], str]] = {}
    for walk, label in zip(walks, labels):
        if walk.align_to is None:
            continue
        source = str(walk.align_to)
        if source not in files:
            files[source] = read_pose_file(walk.align_to)
        per_walk[label] = (files[source], source)
    if not per_walk:
        return None
    if len(names_by_label) == 1:
        priors, source = next(iter(per_walk.values()))
        return site_priors(priors, names_by_label, source)
    return _checked_site_priors(per_walk, names_by_label)


def _checked_site_priors(per_walk: dict[str, tuple[dict[str, np.ndarray], str]],
                         names_by_label: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Site-named priors of several walks, each walk's from its (priors, source); the checks of site_priors."""
    by_source: dict[str, tuple[dict[str, np.ndarray], list[str]]] = {}
    for label, (priors, source) in per_walk.items():
        by_source.setdefault(source, (priors, []))[1].append(label)
    matched: dict[str, dict[str, np.ndarray]] = {}
    for source, (priors, walk_labels_) in by_source.items():
        found = _priors_of_walks(priors, {label: names_by_label[label] for label in walk_labels_})
        if not any(found.values()):
            example = ", ".join(list(priors)[:3])
            first = ", ".join(site_name(label, names_by_label[label][0]) for label in walk_labels_[:3]
                              if names_by_label[label])
            raise InputError(f"--align-to {source}: none of its {len(priors)} poses (e.g. {example}) names a frame "
                             f"of walk{'s' if len(walk_labels_) > 1 else ''} {', '.join(walk_labels_)} (frames "
                             f"such as {first}). Name a walk's frame LABEL/IMAGE (e.g. {first.split(', ')[0]}) or "
                             "by its own name (a bare name applies to every walk with a frame of that name)")
        matched.update(found)
    total = sum(len(names) for names in names_by_label.values())
    site = {site_name(label, name): pose for label, poses in matched.items() for name, pose in poses.items()}
    sources = ", ".join(by_source)
    if len(site) < 3:
        unmatched = [site_name(label, n) for label, names in names_by_label.items() for n in names
                     if n not in matched.get(label, {})]
        raise InputError(f"--align-to {sources}: only {len(site)} of the {total} frames of the {len(names_by_label)} "
                         f"walks have a pose there; first frames without one: {', '.join(unmatched[:3])}. The pose "
                         "file must name the frames as LABEL/IMAGE or as the walk's traversal does (e.g. 00003.jpg)")
    check_prior_spread(np.array([pose[:3, 3] for pose in site.values()]), sources)
    from mapper.console import warn

    for source, (priors, _) in by_source.items():
        others = sorted({key.split("/", 1)[0] for key in priors if "/" in key} - set(names_by_label)
                        - {key.split("/", 1)[0] for names in names_by_label.values() for key in names if "/" in key})
        if others:
            warn(f"--align-to {source}: its poses of {', '.join(others[:5])} name no walk of this build (walks: "
                 f"{', '.join(names_by_label)}); they are not used")
    for label, names in names_by_label.items():
        got = len(matched.get(label, {}))
        if got == 0:
            warn(f"--align-to {sources}: walk {label} has no pose prior; it is placed through the walks it joins "
                 "(alone, it stays unaligned)")
        elif got < len(names):
            first = [site_name(label, n) for n in names if n not in matched[label]][:3]
            warn(f"--align-to {sources}: {len(names) - got} of walk {label}'s {len(names)} frames have no pose there "
                 f"(first: {', '.join(first)}); the alignment uses the other {got}")
    return site


def _kind(value) -> str:
    if value is None:
        return "nothing (an empty document)"
    return {dict: "a mapping", list: "a list", str: "text", bool: "true/false", int: "a number",
            float: "a number"}.get(type(value), type(value).__name__)


def _show(value) -> str:
    return f"{_kind(value)} ({value!r:.60})" if value is not None else "no value"
