"""Features of the frames that are not keyframes (issue 13): cheaper SIFT for the frames only registered by PnP,
and a frame that gives too few that way extracted again as a keyframe. Real frames, real COLMAP databases."""

from pathlib import Path

from mapper import sfm
from mapper.camera import resolve_camera
from mapper.traversal import TraversalOptions, open_traversal

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "hololens-000"


def sample_walk(count: int):
    traversal = open_traversal(SAMPLE / "images", TraversalOptions(max_frames=count))
    camera = resolve_camera(str(SAMPLE / "K.txt"), None, traversal.width, traversal.height)
    return traversal, camera


def test_frames_between_keyframes_get_the_cheaper_sift_and_keyframes_keep_theirs(tmp_path):
    traversal, camera = sample_walk(6)
    names = traversal.names()
    keyframes = names[::3]
    options = sfm.SfmOptions(frame_first_octave=0)  # the cheaper SIFT (the default is the keyframes')
    every = tmp_path / "every.db"
    sfm.extract_features(every, traversal, camera, options, tmp_path / "log.txt", progress=False)
    split = tmp_path / "split.db"
    sfm.extract_features(split, traversal, camera, options, tmp_path / "log.txt", progress=False, keyframes=keyframes)
    default = tmp_path / "default.db"  # by default every frame gets the keyframes' SIFT
    sfm.extract_features(default, traversal, camera, sfm.SfmOptions(), tmp_path / "log.txt", progress=False,
                         keyframes=keyframes)
    assert sfm.feature_counts(default, names) == sfm.feature_counts(every, names)
    full = dict(zip(names, sfm.feature_counts(every, names)))
    cheap = dict(zip(names, sfm.feature_counts(split, names)))
    for name in names:
        if name in keyframes:
            assert cheap[name] == full[name]  # the keyframes' SIFT is the same as without the split
        else:  # without the upsampled octave: fewer, larger-scale features (still enough for PnP here)
            assert options.frame_min_features <= cheap[name] < full[name] / 2


def test_a_frame_with_too_few_cheap_features_is_extracted_again_as_a_keyframe(tmp_path):
    traversal, camera = sample_walk(3)
    names = traversal.names()
    keyframes = names[:1]
    # every other frame falls under the minimum, so each is extracted again with the keyframes' options
    options = sfm.SfmOptions(frame_first_octave=0, frame_min_features=100_000)
    database = tmp_path / "db.db"
    sfm.extract_features(database, traversal, camera, options, tmp_path / "log.txt", progress=False, keyframes=keyframes)
    reference = tmp_path / "reference.db"
    sfm.extract_features(reference, traversal, camera, sfm.SfmOptions(), tmp_path / "log.txt", progress=False)
    assert sfm.feature_counts(database, names) == sfm.feature_counts(reference, names)
    again = sfm.read_descriptors(database, names[1:2])[0]
    assert (again == sfm.read_descriptors(reference, names[1:2])[0]).all()

