"""The matching budget and bounded-memory retrieval: pairs linear in the walk, non-maximum suppression along
time, loops found in a synthetic two-lap walk, the old dense retrieval's results where it was right, and the
memory of retrieval on 3,000 frames x 1,000 descriptors."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse

from benchmarks.bench_retrieval import SyntheticWalkDescriptors, dense_loop_candidates
from mapper import sfm
from mapper.errors import LmapError
from mapper.retrieval import RetrievalOptions, loop_candidates, top_candidates


def random_histograms(num_frames: int, num_words: int = 8, seed: int = 0) -> scipy.sparse.csr_matrix:
    rng = np.random.default_rng(seed)
    dense = rng.random((num_frames, num_words)) * (rng.random((num_frames, num_words)) < 0.5)
    dense /= np.maximum(np.linalg.norm(dense, axis=1, keepdims=True), 1e-12)
    return scipy.sparse.csr_matrix(dense)


@pytest.mark.parametrize("num_frames", [200, 2_000, pytest.param(20_000, marks=pytest.mark.slow)])
def test_pairs_per_frame_are_bounded(num_frames):
    options = sfm.SfmOptions()
    budget, num_loops = sfm.pair_budget(options)
    sequential = sfm.sequential_pairs(num_frames, options.sequential_overlap, options.long_links)
    assert len(sequential) <= (options.sequential_overlap + options.long_links) * num_frames
    assert len(sequential) >= (options.sequential_overlap + options.long_links) * (num_frames - 64)
    retrieval = RetrievalOptions(min_similarity=0.0, max_block_elements=2_000_000)
    loops = top_candidates(random_histograms(num_frames), num_loops, retrieval)
    assert len(loops) <= num_loops * num_frames
    pairs = set(sequential) | {(min(i, j), max(i, j)) for i, j, _ in loops}
    assert len(pairs) <= budget * num_frames
    assert len(pairs) >= len(sequential) + num_loops * num_frames / 2  # loops fill their share (less mutual picks)


def test_sequential_pairs_of_a_long_walk_are_linear():
    options = sfm.SfmOptions()
    per_frame = options.sequential_overlap + options.long_links
    for num_frames in (200, 2_000, 20_000):
        pairs = sfm.sequential_pairs(num_frames, options.sequential_overlap, options.long_links)
        assert per_frame * (num_frames - 64) <= len(pairs) <= per_frame * num_frames


def test_budget_must_hold_the_window():
    with pytest.raises(LmapError, match="pairs_per_frame"):
        sfm.pair_budget(sfm.SfmOptions(pairs_per_frame=8, sequential_overlap=10, long_links=2))
    assert sfm.pair_budget(sfm.SfmOptions(pairs_per_frame=12, sequential_overlap=10, long_links=2)) == (12, 0)


def test_two_candidates_from_one_stretch_give_one():
    # Frame 0 looks like frames 50 and 52 (one place) and a little less like frame 100 (another place).
    rows = np.full((120, 3), [0.0, 0.0, 1.0])
    rows[0] = [1.0, 0.0, 0.0]
    rows[50] = [1.0, 0.1, 0.0]
    rows[52] = [1.0, 0.12, 0.0]
    rows[100] = [1.0, 0.3, 0.0]
    histograms = scipy.sparse.csr_matrix(rows / np.linalg.norm(rows, axis=1, keepdims=True))
    options = RetrievalOptions(min_frame_gap=30, nms_radius=10, min_similarity=0.5)
    first = [(i, j) for i, j, _ in top_candidates(histograms, 2, options) if i == 0]
    assert first == [(0, 50), (0, 100)]
    plain = RetrievalOptions(min_frame_gap=30, nms_radius=1, min_similarity=0.5)
    assert [(i, j) for i, j, _ in top_candidates(histograms, 2, plain) if i == 0] == [(0, 50), (0, 52)]


def test_a_loop_in_a_synthetic_walk_is_found():
    walk = SyntheticWalkDescriptors(120, 120, laps=2, view=2)
    options = RetrievalOptions(num_words=64, num_neighbors=3)
    pairs = loop_candidates(walk, options)
    # Neighbours of the revisit share most landmarks and noise can rank them first: most frames, not all (0.95).
    assert walk.loop_recall(pairs) >= 0.85
    assert len(pairs) <= 3 * len(walk)
    assert all(j - i >= options.min_frame_gap for i, j, _ in pairs)
    assert loop_candidates(walk, options) == pairs  # same seed, same pairs


def test_same_pairs_as_the_dense_code_when_the_whole_walk_is_the_sample():
    walk = SyntheticWalkDescriptors(90, 150, laps=2, seed=3)
    options = RetrievalOptions(num_words=48, nms_radius=1)  # 13,500 descriptors: all train the words, as before
    old = dense_loop_candidates([walk[i] for i in range(len(walk))], options)
    new = loop_candidates(walk, options)
    assert [(i, j) for i, j, _ in new] == [(i, j) for i, j, _ in old]
    assert np.allclose([s for *_, s in new], [s for *_, s in old], atol=1e-9)


class RandomDescriptors:
    """1,000 random SIFT-like descriptors per frame, made on demand (a database read one frame at a time)."""

    def __init__(self, num_frames: int, per_frame: int):
        self.num_frames, self.per_frame = num_frames, per_frame

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> np.ndarray:
        return np.random.default_rng(i).integers(0, 256, (self.per_frame, 128), dtype=np.uint8)


@pytest.mark.slow
def test_retrieval_memory_is_bounded_on_3000_frames():
    # The dense code needed 3,000 x 1,000 x 128 float32 descriptors (1.5 GB) plus 3,000^2 float64 and int64 arrays.
    walk = RandomDescriptors(3_000, 1_000)
    options = RetrievalOptions(num_words=64, num_neighbors=2)
    tracemalloc.start()
    try:
        pairs = loop_candidates(walk, options)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(pairs) <= 2 * len(walk)
    assert peak < 300e6, f"retrieval peaked at {peak / 1e6:.0f} MB"
