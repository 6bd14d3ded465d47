"""Benchmark: loop retrieval with bounded memory (mapper.retrieval) against the dense code it replaced.

    .venv/bin/python benchmarks/bench_retrieval.py [--frames 400,3000,10000] [--per-frame 300]

Synthetic SIFT-like descriptors of a walk driven twice round a loop (:class:`SyntheticWalkDescriptors`: frame i
stands at loop position i mod L and sees the landmarks near it, each a few noisy prototype descriptors), generated
lazily per frame from the seed. Each method runs in its own process, so that its peak RSS (ru_maxrss) is its own:

  dense:   the pre-issue-13 algorithm, kept below as ``dense_loop_candidates``: every descriptor of the walk in
           memory and concatenated as float32, words for the whole walk, a dense N x N cosine similarity, top-k
  bounded: ``mapper.retrieval.loop_candidates`` reading one frame at a time (the way match_walk reads the
           database): a per-frame training sample, sparse TF-IDF, similarities in blocks, top-k with NMS along time

Prints seconds, peak RSS (and the RSS of the process before retrieval), the candidate pairs and the loop recall
(frames of the second lap with a candidate within 4 positions of their true revisit: at least half the landmarks shared), with bounded/dense ratios.
Same options for both (mapper.retrieval's defaults; the dense code has no NMS). Asserts nothing; seed 0.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapper.retrieval import RetrievalOptions, loop_candidates  # noqa: E402


class SyntheticWalkDescriptors(Sequence):
    """Descriptors of a walk of ``num_frames`` frames round a loop ``laps`` times, frame i read on ``self[i]``.

    Landmark l sits at loop position l; frame i (position ``i mod loop_length``) sees the landmarks within
    ``view`` positions, each drawn as one of its ``prototypes`` fixed random descriptors plus noise, and a
    quarter of its descriptors are clutter (random). Deterministic in (seed, i); nothing is cached.
    """

    def __init__(self, num_frames: int, per_frame: int, laps: int = 2, seed: int = 0, view: int = 4,
                 prototypes: int = 24):
        self.num_frames, self.per_frame, self.seed, self.view, self.prototypes = num_frames, per_frame, seed, view, prototypes
        self.loop_length = max(1, -(-num_frames // laps))

    def __len__(self) -> int:
        return self.num_frames

    def position(self, i: int) -> int:
        return i % self.loop_length

    def landmark(self, index: int) -> np.ndarray:
        rng = np.random.default_rng((self.seed, 1, index % self.loop_length))
        return rng.integers(0, 256, (self.prototypes, 128)).astype(np.float32)

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < self.num_frames:
            raise IndexError(i)
        rng = np.random.default_rng((self.seed, 0, i))
        x = self.position(i)
        seen = np.arange(x - self.view, x + self.view + 1)
        clutter = self.per_frame // 4
        which = rng.integers(0, len(seen), self.per_frame - clutter)
        out = np.empty((self.per_frame, 128), dtype=np.float32)
        row = 0
        for k, landmark in enumerate(seen):
            take = np.flatnonzero(which == k)
            if len(take):
                out[row:row + len(take)] = self.landmark(int(landmark))[rng.integers(0, self.prototypes, len(take))]
                row += len(take)
        out[:row] += rng.normal(0.0, 12.0, (row, 128))
        out[row:] = rng.integers(0, 256, (self.per_frame - row, 128))
        return np.clip(out, 0, 255).astype(np.uint8)

    def loop_recall(self, pairs: list[tuple[int, int, float]], tolerance: int = 4) -> float:
        """Share of second-lap frames with a candidate (in an earlier lap) within ``tolerance`` loop positions."""
        found = set()
        for i, j, _ in pairs:
            if i // self.loop_length != j // self.loop_length:
                d = abs(self.position(i) - self.position(j))
                if min(d, self.loop_length - d) <= tolerance:
                    found.add(j)
        second_lap = range(self.loop_length, self.num_frames)
        return len(found & set(second_lap)) / max(1, len(second_lap))


def dense_loop_candidates(descriptors: list[np.ndarray], options: RetrievalOptions) -> list[tuple[int, int, float]]:
    """The retrieval that lmap used before issue 13 (mapper/retrieval.py at commit a3b5bd3), unchanged but for the
    k-means fit on a float64 sample (as lmap's now: the same words): the plain alternative. Holds every descriptor
    as float32, a dense N x N similarity and an N x N gap mask."""
    from sklearn.cluster import MiniBatchKMeans

    if options.num_neighbors <= 0 or len(descriptors) <= options.min_frame_gap:
        return []
    rng = np.random.default_rng(options.seed)
    nonempty = [d for d in descriptors if len(d)]
    if not nonempty:
        histograms = np.zeros((len(descriptors), 1))
    else:
        all_descriptors = np.concatenate(nonempty).astype(np.float32)
        num_words = min(options.num_words, max(2, len(all_descriptors) // 4))
        if len(all_descriptors) > options.max_training_descriptors:
            sample = all_descriptors[rng.choice(len(all_descriptors), options.max_training_descriptors,
                                                replace=False)]
        else:
            sample = all_descriptors
        kmeans = MiniBatchKMeans(n_clusters=num_words, random_state=options.seed, n_init=1, batch_size=4096,
                                 max_iter=50)
        kmeans.fit(sample.astype(np.float64))
        kmeans.cluster_centers_ = kmeans.cluster_centers_.astype(np.float32)
        counts = np.zeros((len(descriptors), num_words), dtype=np.float64)
        for i, d in enumerate(descriptors):
            if len(d):
                words = kmeans.predict(d.astype(np.float32))
                np.add.at(counts[i], words, 1.0)
        document_frequency = np.count_nonzero(counts, axis=0)
        idf = np.log(len(descriptors) / np.maximum(document_frequency, 1))
        tfidf = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1.0) * idf
        norms = np.linalg.norm(tfidf, axis=1, keepdims=True)
        histograms = tfidf / np.maximum(norms, 1e-12)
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


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def child(method: str, frames: int, per_frame: int) -> dict:
    walk = SyntheticWalkDescriptors(frames, per_frame)
    options = RetrievalOptions()
    before = peak_rss_mb()
    t0 = time.perf_counter()
    c0 = time.process_time()
    if method == "dense":
        # The old match_walk read every frame's descriptors into a list first (sfm.read_descriptors).
        pairs = dense_loop_candidates([walk[i] for i in range(len(walk))], options)
    else:
        pairs = loop_candidates(walk, options)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "cpu_seconds": time.process_time() - c0, "rss_before_mb": before,
            "peak_rss_mb": peak_rss_mb(), "pairs": len(pairs), "loop_recall": walk.loop_recall(pairs)}


def run_child(method: str, frames: int, per_frame: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", method, "--frames", str(frames),
                          "--per-frame", str(per_frame)], capture_output=True, text=True)
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", default="400,3000,10000", help="walk lengths, comma-separated")
    parser.add_argument("--per-frame", type=int, default=300, help="descriptors per frame")
    parser.add_argument("--child", choices=("dense", "bounded"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, int(args.frames), args.per_frame)))
        return
    print(f"loop retrieval, synthetic two-lap walk, {args.per_frame} descriptors per frame, "
          f"RetrievalOptions() defaults; each run in its own process")
    print(f"{'frames':>7} {'method':>8} {'seconds':>8} {'cpu/wall':>8} {'peak RSS MB':>11} {'(start)':>8} "
          f"{'pairs':>7} {'loop recall':>11}")
    for frames in [int(f) for f in args.frames.split(",")]:
        results = {}
        for method in ("dense", "bounded"):
            r = results[method] = run_child(method, frames, args.per_frame)
            if "error" in r:
                print(f"{frames:>7} {method:>8} failed: {r['error']}")
                continue
            print(f"{frames:>7} {method:>8} {r['seconds']:>8.1f} {r['cpu_seconds'] / r['seconds']:>8.2f} "
                  f"{r['peak_rss_mb']:>11.0f} {r['rss_before_mb']:>8.0f} {r['pairs']:>7} {r['loop_recall']:>11.2f}")
        dense, bounded = results["dense"], results["bounded"]
        if "error" not in dense and "error" not in bounded:
            extra = (bounded["peak_rss_mb"] - bounded["rss_before_mb"]) / max(1.0, dense["peak_rss_mb"] - dense["rss_before_mb"])
            print(f"{frames:>7} {'ratio':>8} {bounded['seconds'] / dense['seconds']:>8.2f} {'':>8} "
                  f"{bounded['peak_rss_mb'] / dense['peak_rss_mb']:>11.2f} {'':>8}   bounded/dense "
                  f"(retrieval's own memory above the start: {extra:.2f})")


if __name__ == "__main__":
    main()
