"""Loop-closure candidates by image retrieval: a bag of visual words over the walk's own SIFT descriptors.

COLMAP's loop detection downloads a vocabulary tree (and aborts the process when offline), so the
vocabulary is learned here from the traversal itself: k-means (scikit-learn, seeded) over a sample of
descriptors, TF-IDF weighted word histograms, cosine similarity. For each frame the most similar frames
that are not already its sequential neighbours become candidate pairs; geometric verification in
pycolmap then keeps the real ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import MiniBatchKMeans


@dataclass(kw_only=True)
class RetrievalOptions:
    """Loop-closure retrieval."""

    num_words: int = 512  # vocabulary size (k-means clusters); more words = more selective matching
    max_training_descriptors: int = 60_000  # descriptors sampled to learn the words (speed bound)
    num_neighbors: int = 6  # candidate pairs per frame (0 turns loop retrieval off)
    min_frame_gap: int = 30  # frames closer than this in the recording are left to sequential matching
    min_similarity: float = 0.05  # cosine similarity below which a candidate is not worth matching
    seed: int = 0  # k-means and sampling seed (determinism)


def loop_candidates(descriptors: list[np.ndarray], options: RetrievalOptions) -> list[tuple[int, int, float]]:
    """Candidate loop pairs ``(i, j, similarity)`` with ``i < j`` over frames in recording order.

    ``descriptors[i]`` is frame i's ``(n_i, 128)`` SIFT descriptor array (uint8 or float).
    """
    if options.num_neighbors <= 0 or len(descriptors) <= options.min_frame_gap:
        return []
    histograms = word_histograms(descriptors, options)
    similarity = histograms @ histograms.T
    n = len(descriptors)
    index = np.arange(n)
    too_close = np.abs(index[:, None] - index[None, :]) < options.min_frame_gap
    similarity[too_close] = -1.0
    pairs: dict[tuple[int, int], float] = {}
    for i in range(n):
        order = np.argsort(-similarity[i], kind="stable")[:options.num_neighbors]
        for j in order:
            score = float(similarity[i, j])
            if score < options.min_similarity:
                break
            key = (min(i, int(j)), max(i, int(j)))
            pairs[key] = max(score, pairs.get(key, -1.0))
    return sorted((i, j, s) for (i, j), s in pairs.items())


def word_histograms(descriptors: list[np.ndarray], options: RetrievalOptions) -> np.ndarray:
    """L2-normalised TF-IDF bag-of-words vectors, one row per frame."""
    rng = np.random.default_rng(options.seed)
    nonempty = [d for d in descriptors if len(d)]
    if not nonempty:
        return np.zeros((len(descriptors), 1))
    all_descriptors = np.concatenate(nonempty).astype(np.float32)
    num_words = min(options.num_words, max(2, len(all_descriptors) // 4))
    if len(all_descriptors) > options.max_training_descriptors:
        sample = all_descriptors[rng.choice(len(all_descriptors), options.max_training_descriptors, replace=False)]
    else:
        sample = all_descriptors
    kmeans = MiniBatchKMeans(n_clusters=num_words, random_state=options.seed, n_init=1, batch_size=4096,
                             max_iter=50)
    kmeans.fit(sample)
    counts = np.zeros((len(descriptors), num_words), dtype=np.float64)
    for i, d in enumerate(descriptors):
        if len(d):
            words = kmeans.predict(d.astype(np.float32))
            np.add.at(counts[i], words, 1.0)
    document_frequency = np.count_nonzero(counts, axis=0)
    idf = np.log(len(descriptors) / np.maximum(document_frequency, 1))
    tfidf = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1.0) * idf
    norms = np.linalg.norm(tfidf, axis=1, keepdims=True)
    return tfidf / np.maximum(norms, 1e-12)
