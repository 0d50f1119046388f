"""Which frame pairs to register: every consecutive pair, plus loop-closure candidates.

While the number of pairs is affordable, every pair is tried. Beyond ``max_all_pairs`` each frame
gets at most ``candidates_per_frame`` earlier partners, ranked by appearance (bag of words on the
already-extracted descriptors) and by proximity in the odometry estimate, so the number of pairs
grows linearly with the sequence instead of quadratically.
"""

from __future__ import annotations

import numpy as np
from scipy.cluster.vq import kmeans2


def odometry_pairs(n: int) -> list[tuple[int, int]]:
    return [(k, k + 1) for k in range(n - 1)]


def bag_of_words(
    descriptors: list[np.ndarray], words: int = 64, seed: int = 0, sample_per_frame: int = 200
) -> np.ndarray:
    """tf-idf histograms [N x words] (L2-normalized) over a vocabulary learnt from these frames."""
    rng = np.random.default_rng(seed)
    sample = [d[rng.choice(len(d), min(len(d), sample_per_frame), replace=False)] for d in descriptors if len(d)]
    if not sample:
        return np.zeros((len(descriptors), words))
    data = np.concatenate(sample).astype(np.float64)
    words = min(words, len(data))
    centroids, _ = kmeans2(data, words, minit="++", seed=seed)
    hist = np.zeros((len(descriptors), words))
    for k, d in enumerate(descriptors):
        if len(d):
            hist[k] = np.bincount(nearest_word(d, centroids), minlength=words)
    df = (hist > 0).sum(0)
    idf = np.log((len(descriptors) + 1) / (df + 1))
    tfidf = hist / np.maximum(hist.sum(1, keepdims=True), 1) * idf
    return tfidf / np.maximum(np.linalg.norm(tfidf, axis=1, keepdims=True), 1e-12)


def nearest_word(d: np.ndarray, centroids: np.ndarray, rows: int = 32) -> np.ndarray:
    """[N] index of the centroid nearest each descriptor d [N x D] (by squared distance). A
    few rows at a time: the differences of all N at once ([N x W x D] float64, 67 MB
    for 1024 ALIKED descriptors and 64 words) took about twice as long, for the same words."""
    chunks = [
        np.argmin(((d[s : s + rows, None, :] - centroids[None]) ** 2).sum(-1), axis=1) for s in range(0, len(d), rows)
    ]
    return np.concatenate(chunks) if chunks else np.zeros(0, np.intp)


class Appearance:
    """The keyframes' bag-of-words histograms, computed once when first needed: loop-candidate
    ranking and relocalization share them."""

    def __init__(self, descriptors: list[np.ndarray], seed: int = 0):
        self.descriptors, self.seed = descriptors, seed
        self._bow: np.ndarray | None = None

    @property
    def bow(self) -> np.ndarray:
        if self._bow is None:
            self._bow = bag_of_words(self.descriptors, seed=self.seed)
        return self._bow


def loop_candidates(
    n: int,
    appearance: Appearance,
    positions: np.ndarray | None,
    max_all_pairs: int,
    per_frame: int,
    chains: np.ndarray | None = None,
) -> list[tuple[int, int]]:
    """Non-consecutive pairs (i < j - 1) to try as loop closures. ``positions`` are comparable only
    between frames of one chain (``chains`` [N] labels): across chains only appearance ranks."""
    all_pairs = [(i, j) for j in range(n) for i in range(j - 1)]
    if len(all_pairs) <= max_all_pairs:
        return all_pairs
    bow = appearance.bow
    sim = bow @ bow.T
    chosen: set[tuple[int, int]] = set()
    half = max(1, per_frame // 2)
    for j in range(2, n):
        earlier = np.arange(j - 1)
        by_look = earlier[np.argsort(-sim[j, earlier], kind="stable")][:half]
        chosen.update((int(i), j) for i in by_look)
        if positions is not None:
            same = earlier if chains is None else earlier[chains[earlier] == chains[j]]
            dist = np.linalg.norm(positions[same] - positions[j], axis=1)
            near = [int(i) for i in same[np.argsort(dist, kind="stable")] if (int(i), j) not in chosen]
            chosen.update((i, j) for i in near[: per_frame - half])
    return sorted(chosen, key=lambda p: (p[1], p[0]))


def relocalization_candidates(
    unregistered: list[int],
    registered: list[int],
    appearance: Appearance,
    tried: set,
    per_frame: int,
) -> list[tuple[int, int]]:
    """For each keyframe outside the registered ones, the ``per_frame`` registered keyframes it has
    not been tried with, most similar in appearance first."""
    if not unregistered or not registered or per_frame == 0:
        return []
    bow = appearance.bow
    out: set[tuple[int, int]] = set()
    reg = np.array(registered)
    for u in unregistered:
        order = reg[np.argsort(-(bow[reg] @ bow[u]), kind="stable")]
        fresh = [int(k) for k in order if (min(u, int(k)), max(u, int(k))) not in tried]
        out.update((min(u, k), max(u, k)) for k in fresh[:per_frame])
    return sorted(out, key=lambda p: (p[1], p[0]))


def mutual_neighbours(a: np.ndarray, b: np.ndarray, min_similarity: float = 0.75) -> int:
    """Descriptors of ``a`` [N x D] and ``b`` [M x D] that are each other's nearest neighbour with
    a cosine similarity of at least ``min_similarity``: a matching-free estimate of how much two
    frames share, for the cost of one matrix product. (Without the threshold, unrelated descriptor
    sets have chance mutual neighbours for about half their points.)"""
    if len(a) == 0 or len(b) == 0:
        return 0
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    sim = a.astype(np.float32) @ b.astype(np.float32).T
    ab, ba = sim.argmax(1), sim.argmax(0)
    mutual = ba[ab] == np.arange(len(a))
    return int(np.sum(mutual & (sim[np.arange(len(a)), ab] >= min_similarity)))


def screened_order(pairs: list[tuple[int, int]], descriptors: list[np.ndarray]) -> dict[int, list[tuple[int, int]]]:
    """Each later frame's candidates, most mutual nearest neighbours first (ties: earlier frame)."""
    score = {p: mutual_neighbours(descriptors[p[0]], descriptors[p[1]]) for p in pairs}
    by_frame: dict[int, list[tuple[int, int]]] = {}
    for p in sorted(pairs, key=lambda p: (p[1], -score[p], p[0])):
        by_frame.setdefault(p[1], []).append(p)
    return by_frame
