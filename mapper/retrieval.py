"""Loop-closure candidates by image retrieval: a bag of visual words over the walk's own SIFT descriptors.

COLMAP's loop detection downloads a vocabulary tree (and aborts the process when offline), so the
vocabulary is learned here from the traversal itself: k-means (scikit-learn, seeded) over a sample of
descriptors, TF-IDF weighted word histograms, cosine similarity. For each frame the most similar frames
that are not already its sequential neighbours, at most one per stretch of the recording (non-maximum
suppression along time), become candidate pairs; geometric verification in pycolmap then keeps the real ones.

Memory is bounded by the vocabulary's sample and one block of similarities, not by the walk: descriptors are
read one frame at a time (``descriptors`` may be any sequence that loads frame i on ``descriptors[i]``), the
training sample is drawn per frame (never the whole walk concatenated), the TF-IDF histograms are a sparse
matrix (scipy.sparse, one row per frame) and similarities are computed for a block of query frames at a time
(never an N x N array). Word prediction runs on every core (scikit-learn's OpenMP threads) in large chunks, the
similarity blocks in BLAS; the small, bounded k-means fit on one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from sklearn.cluster import MiniBatchKMeans
from threadpoolctl import threadpool_limits

PREDICT_CHUNK = 65_536  # descriptors given words per call (32 MB as float32)


@dataclass(kw_only=True)
class RetrievalOptions:
    """Loop-closure retrieval."""

    num_words: int = 512  # vocabulary size (k-means clusters); more words = more selective matching
    max_training_descriptors: int = 60_000  # descriptors sampled (spread over all frames) to learn the words
    num_neighbors: int = 6  # candidate pairs per frame at most (0 turns loop retrieval off)
    min_frame_gap: int = 30  # frames closer than this in the recording are left to sequential matching
    # Non-maximum suppression along time: a candidate closer than this (recording positions) to a better
    # candidate of the same frame is dropped, so that k candidates are k places, not k neighbours of one place.
    # 1 turns it off (the plain top-k).
    nms_radius: int = 10
    min_similarity: float = 0.05  # cosine similarity below which a candidate is not worth matching
    # Similarities computed at once (query frames x frames): bounds the memory of the search (float64: 32 MB).
    max_block_elements: int = 4_000_000
    seed: int = 0  # k-means and sampling seed (determinism)


def loop_candidates(descriptors: Sequence[np.ndarray], options: RetrievalOptions,
                    num_neighbors: int | None = None) -> list[tuple[int, int, float]]:
    """Candidate loop pairs ``(i, j, similarity)`` with ``i < j`` over frames in recording order.

    ``descriptors[i]`` is frame i's ``(n_i, 128)`` SIFT descriptor array (uint8 or float); it is read twice
    (sample, words), one frame at a time. ``num_neighbors`` overrides ``options.num_neighbors`` (a caller's
    pair budget). Each frame proposes at most that many candidates, so there are at most N x k pairs.
    """
    k = options.num_neighbors if num_neighbors is None else num_neighbors
    if k <= 0 or len(descriptors) <= options.min_frame_gap:
        return []
    histograms = word_histograms(descriptors, options)
    if histograms.nnz == 0:
        return []
    pairs: dict[tuple[int, int], float] = {}
    for i, j, score in top_candidates(histograms, k, options):
        key = (min(i, j), max(i, j))
        pairs[key] = max(score, pairs.get(key, -1.0))
    return sorted((i, j, s) for (i, j), s in pairs.items())


def top_candidates(histograms: scipy.sparse.csr_matrix, k: int,
                   options: RetrievalOptions) -> list[tuple[int, int, float]]:
    """For each frame i, up to ``k`` ``(i, j, cosine)``: the best frames at least ``min_frame_gap`` away, above
    ``min_similarity``, each at least ``nms_radius`` positions from every better one kept; ties go to the earlier
    frame. Computed in blocks of query frames (``max_block_elements``)."""
    n = histograms.shape[0]
    radius = max(1, options.nms_radius)
    # Each kept candidate suppresses at most 2 * (radius - 1) others: the best k * (2 * radius - 1) always suffice.
    shortlist = min(n, k * (2 * radius - 1))
    block = max(1, min(n, options.max_block_elements // n))
    database = histograms.T.tocsc()
    index = np.arange(n)
    found = []
    for start in range(0, n, block):
        stop = min(n, start + block)
        similarity = _dense_product(histograms[start:stop], database, options.max_block_elements)  # (block, n)
        rows = index[start:stop]
        for row, i in enumerate(rows):  # a band per row: no (block, n) index arithmetic
            similarity[row, max(0, i - options.min_frame_gap + 1):i + options.min_frame_gap] = -1.0
        if shortlist < n:
            best = np.argpartition(similarity, n - shortlist, axis=1)[:, n - shortlist:]
            threshold = np.take_along_axis(similarity, best, axis=1).min(axis=1)
            tied = (similarity >= threshold[:, None]).sum(axis=1) > shortlist
        for row, i in enumerate(rows):
            scores = similarity[row]
            if shortlist >= n:
                candidates = index
            elif tied[row]:  # ties at the shortlist's end: all of them, the same choice as a full sort
                candidates = np.flatnonzero(scores >= threshold[row])
            else:
                candidates = best[row]
            order = candidates[np.lexsort((candidates, -scores[candidates]))]
            kept: list[int] = []
            for j in order:
                score = float(scores[j])
                if score < options.min_similarity or len(kept) == k:
                    break
                if all(abs(int(j) - other) >= radius for other in kept):
                    kept.append(int(j))
                    found.append((int(i), int(j), score))
    return found


def _dense_product(queries: scipy.sparse.csr_matrix, database: scipy.sparse.csc_matrix,
                   max_elements: int) -> np.ndarray:
    """``queries @ database`` as a dense array: bag-of-words rows are nearly dense, where BLAS beats sparse x sparse
    by orders of magnitude; the database side is densified in column chunks of at most ``max_elements``."""
    out = np.empty((queries.shape[0], database.shape[1]), dtype=np.float64)
    q = queries.toarray()
    step = max(1, max_elements // max(1, database.shape[0]))
    for start in range(0, database.shape[1], step):
        stop = min(database.shape[1], start + step)
        out[:, start:stop] = q @ database[:, start:stop].toarray()
    return out


def training_sample(descriptors: Sequence[np.ndarray], options: RetrievalOptions) -> np.ndarray:
    """float32 descriptors to learn the words from: all of them when they fit ``max_training_descriptors`` (in
    recording order), otherwise a seeded sample from every frame in proportion to its count. Frames are read one
    at a time; only the sample is kept."""
    counts = np.array([len(descriptors[i]) for i in range(len(descriptors))], dtype=np.int64)
    total = int(counts.sum())
    if total <= options.max_training_descriptors:
        return np.concatenate([np.asarray(descriptors[i], dtype=np.float32)
                               for i in range(len(descriptors)) if counts[i]])
    rng = np.random.default_rng(options.seed)
    # Largest-remainder quotas: exactly max_training_descriptors in all, proportional to each frame's count.
    share = counts * (options.max_training_descriptors / total)
    quota = np.floor(share).astype(np.int64)
    remainder = options.max_training_descriptors - int(quota.sum())
    quota[np.argsort(-(share - quota), kind="stable")[:remainder]] += 1
    parts = []
    for i in range(len(descriptors)):
        if quota[i]:
            d = np.asarray(descriptors[i])
            parts.append(d[np.sort(rng.choice(len(d), int(quota[i]), replace=False))].astype(np.float32))
    return np.concatenate(parts)


def word_histograms(descriptors: Sequence[np.ndarray], options: RetrievalOptions) -> scipy.sparse.csr_matrix:
    """L2-normalised TF-IDF bag-of-words vectors, one sparse row per frame (an empty frame: an empty row)."""
    n = len(descriptors)
    if not any(len(descriptors[i]) for i in range(n)):
        return scipy.sparse.csr_matrix((n, 1))
    sample = training_sample(descriptors, options)
    num_words = min(options.num_words, max(2, len(sample) // 4))
    kmeans = MiniBatchKMeans(n_clusters=num_words, random_state=options.seed, n_init=1, batch_size=4096,
                             max_iter=50)
    # The fit is bounded by the sample, and its ~700 small mini-batch steps each synchronise the threads: on a
    # loaded 2-core machine two threads took 10x the wall time of one (172 s against 17 s for 512 words). The
    # heavy part, words for every descriptor of the walk, runs on every core in large chunks below.
    # The sample in float64: scikit-learn's k-means++ seeding computes float32 distances through a chunked
    # upcasting path, 90 % of the fit's time (hololens-000's 134 keyframes: 35 s CPU for the whole retrieval);
    # float64 goes straight to BLAS (the fit 6 s). Same seeding, same words up to rounding.
    with threadpool_limits(limits=1, user_api="openmp"):
        kmeans.fit(sample.astype(np.float64))
    del sample
    kmeans.cluster_centers_ = kmeans.cluster_centers_.astype(np.float32)  # predict on the float32 descriptors
    indptr = [0]
    words: list[np.ndarray] = []
    term_frequency: list[np.ndarray] = []

    def predict(chunk: list[np.ndarray]) -> None:
        # One predict call per chunk of frames: large enough to keep every core busy, bounded in memory.
        if not chunk:
            return
        labels = kmeans.predict(np.concatenate(chunk)) if any(len(d) for d in chunk) else np.empty(0, np.int64)
        for frame_labels in np.split(labels, np.cumsum([len(d) for d in chunk])[:-1]):
            if len(frame_labels):
                counts = np.bincount(frame_labels, minlength=num_words)
                present = np.flatnonzero(counts)
                words.append(present)
                term_frequency.append(counts[present] / counts.sum())
            indptr.append(indptr[-1] + (len(present) if len(frame_labels) else 0))

    chunk: list[np.ndarray] = []
    size = 0
    for i in range(n):
        d = np.asarray(descriptors[i], dtype=np.float32).reshape(-1, 128)
        chunk.append(d)
        size += len(d)
        if size >= PREDICT_CHUNK:
            predict(chunk)
            chunk, size = [], 0
    predict(chunk)
    columns = np.concatenate(words)
    document_frequency = np.bincount(columns, minlength=num_words)
    idf = np.log(n / np.maximum(document_frequency, 1))
    values = np.concatenate(term_frequency) * idf[columns]
    tfidf = scipy.sparse.csr_matrix((values, columns, np.asarray(indptr)), shape=(n, num_words))
    norms = np.sqrt(np.asarray(tfidf.multiply(tfidf).sum(axis=1)).ravel())
    return (scipy.sparse.diags(1.0 / np.maximum(norms, 1e-12)) @ tfidf).tocsr()
