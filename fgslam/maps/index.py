"""Place recognition over a map's keyframes: which keyframes of a saved map look like a query keyframe.

A keyframe's descriptors are the descriptors of the landmarks it observes (``observations.csv`` +
``descriptors.csv``). :class:`PlaceIndex` puts every landmark descriptor of one map in a faiss index (exact
search: ``IndexBinaryFlat``, Hamming distance, for ORB; ``IndexFlatL2`` for SIFT), matches a query's descriptors
to their two nearest landmarks (Lowe's ratio test, and a Hamming limit for ORB) and lets each match vote for the
keyframes that observe the matched landmark. Keyframes are ranked by votes normalised by the square root of the
keyframe's own descriptor count (a keyframe that sees many landmarks does not win by size alone).

The matches themselves (query row -> landmark id) are what the geometric verification (:mod:`fgslam.maps.verify`)
starts from: a place is only a candidate until PnP and 3-D-3-D RANSAC agree on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fgslam.io.mapformat import MapData

# ORB: a match must be at most this many bits apart (of 256) and pass the ratio test
ORB_MAX_HAMMING = 64
RATIO = 0.8


@dataclass(frozen=True)
class DescriptorMatches:
    """Query rows matched to landmarks of the indexed map: ``query_rows[i]`` -> ``landmark_ids[i]``, at distance
    ``distances[i]`` (Hamming bits for ORB, L2 for SIFT)."""

    query_rows: np.ndarray
    landmark_ids: np.ndarray
    distances: np.ndarray

    def __len__(self) -> int:
        return len(self.query_rows)


@dataclass(frozen=True)
class PlaceCandidate:
    """A keyframe of the indexed map ranked for a query: its index, the votes it got and its score."""

    keyframe_index: int
    votes: int
    score: float


def keyframe_landmarks(m: MapData) -> dict[int, np.ndarray]:
    """Landmark ids observed by each keyframe of ``m`` (keyframe index -> sorted unique ids)."""
    obs = np.asarray(m.observations)
    out: dict[int, np.ndarray] = {}
    if len(obs) == 0:
        return {int(k): np.zeros(0, dtype=np.int64) for k in m.keyframe_index.tolist()}
    kf = obs[:, 1].astype(np.int64)
    lm = obs[:, 0].astype(np.int64)
    order = np.argsort(kf, kind="stable")
    kf, lm = kf[order], lm[order]
    bounds = np.flatnonzero(np.diff(kf)) + 1
    for ks, ls in zip(np.split(kf, bounds), np.split(lm, bounds), strict=True):
        if len(ks):
            out[int(ks[0])] = np.unique(ls)
    for k in m.keyframe_index.tolist():
        out.setdefault(int(k), np.zeros(0, dtype=np.int64))
    return out


def keyframe_descriptors(m: MapData, keyframe_index: int) -> tuple[np.ndarray, np.ndarray]:
    """The landmark ids a keyframe observes and their descriptors (rows in the same order)."""
    if m.descriptors is None:
        raise ValueError("the map has no descriptors")
    ids = keyframe_landmarks(m)[int(keyframe_index)]
    row = _row_of(m)
    return ids, np.asarray(m.descriptors)[[row[int(j)] for j in ids.tolist()]]


def _faiss() -> Any:
    """faiss, imported on first use (its loader probes numpy.core, a DeprecationWarning under numpy 2)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import faiss
    return faiss


def _row_of(m: MapData) -> dict[int, int]:
    return {int(j): i for i, j in enumerate(m.landmark_ids.tolist())}


class PlaceIndex:
    """A faiss index over the landmark descriptors of one map, voting for its keyframes.

    ``PlaceIndex(map_data)``; :meth:`match` finds the landmark each query descriptor is (ratio test),
    :meth:`query` ranks the map's keyframes for a set of query descriptors (a keyframe of another map).
    """

    def __init__(self, m: MapData, ratio: float = RATIO, orb_max_hamming: int = ORB_MAX_HAMMING) -> None:
        faiss = _faiss()

        if m.descriptors is None or m.features not in ("orb", "sift"):
            raise ValueError("a place index needs a map with ORB or SIFT descriptors (map format version 2)")
        self.features = m.features
        self.ratio = float(ratio)
        self.orb_max_hamming = int(orb_max_hamming)
        self.landmark_ids = np.asarray(m.landmark_ids, dtype=np.int64)
        d = np.asarray(m.descriptors)
        if self.features == "orb":
            self._index = faiss.IndexBinaryFlat(8 * d.shape[1])
            self._index.add(np.ascontiguousarray(d.astype(np.uint8)))
        else:
            self._index = faiss.IndexFlatL2(d.shape[1])
            self._index.add(np.ascontiguousarray(d.astype(np.float32)))
        # landmark row -> keyframes observing it (CSR arrays), for the votes
        row = _row_of(m)
        per_kf = keyframe_landmarks(m)
        self._kf_size = {k: len(v) for k, v in per_kf.items()}
        pairs = [(row[int(j)], k) for k, ids in per_kf.items() for j in ids.tolist() if int(j) in row]
        pairs.sort()
        rows = np.array([p[0] for p in pairs], dtype=np.int64)
        self._kf_of_row = np.array([p[1] for p in pairs], dtype=np.int64)
        self._row_start = np.searchsorted(rows, np.arange(len(self.landmark_ids) + 1))

    def __len__(self) -> int:
        return len(self.landmark_ids)

    def match(self, descriptors: np.ndarray) -> DescriptorMatches:
        """The landmark each query descriptor matches (nearest, passing the ratio test), if any."""
        q = np.asarray(descriptors)
        if len(q) == 0 or len(self.landmark_ids) < 2:
            empty = np.zeros(0, dtype=np.int64)
            return DescriptorMatches(empty, empty, np.zeros(0))
        if self.features == "orb":
            dist, nn = self._index.search(np.ascontiguousarray(q.astype(np.uint8)), 2)
            dist = dist.astype(float)
            ok = (dist[:, 0] <= self.orb_max_hamming) & (dist[:, 0] < self.ratio * dist[:, 1])
        else:
            d2, nn = self._index.search(np.ascontiguousarray(q.astype(np.float32)), 2)
            dist = np.sqrt(np.maximum(d2, 0.0))
            ok = dist[:, 0] < self.ratio * dist[:, 1]
        rows = np.flatnonzero(ok & (nn[:, 0] >= 0))
        return DescriptorMatches(rows.astype(np.int64), self.landmark_ids[nn[rows, 0]], dist[rows, 0])

    def query(self, descriptors: np.ndarray, top_k: int = 5,
              matches: DescriptorMatches | None = None) -> list[PlaceCandidate]:
        """The ``top_k`` keyframes of the map that the query descriptors vote for, best first."""
        mt = self.match(descriptors) if matches is None else matches
        if len(mt) == 0:
            return []
        row_of_id = {int(j): i for i, j in enumerate(self.landmark_ids.tolist())}
        votes: dict[int, int] = {}
        for j in mt.landmark_ids.tolist():
            r = row_of_id[int(j)]
            for k in self._kf_of_row[self._row_start[r]:self._row_start[r + 1]].tolist():
                votes[k] = votes.get(k, 0) + 1
        ranked = sorted(((v / np.sqrt(max(1, self._kf_size.get(k, 1))), v, k) for k, v in votes.items()),
                        reverse=True)
        return [PlaceCandidate(int(k), int(v), float(s)) for s, v, k in ranked[:top_k]]
