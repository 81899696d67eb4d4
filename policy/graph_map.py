"""The topological map of one episode (DUET `GraphMap`, NavGPT-2 §3.2): visited and ghost nodes.

Visited nodes are the viewpoints the agent stood on; ghost nodes are viewpoints seen as candidates but not yet
visited. Edges are the observed (viewpoint -> candidate) pairs, weighted by their 3-D distance; shortest paths and
distances on this *partial* graph drive the GASA attention bias, the position features and multi-hop moves.

Node embeddings (DUET `update_node_embed`) are not kept here: `policy.features.node_embeddings` computes them
from the decision log's recipes, for the rollout and the loss alike.
"""

from __future__ import annotations

import numpy as np


class GraphMap:
    def __init__(self) -> None:
        self.nodes: list[str] = []  # known viewpoints, in order of discovery
        self.index: dict[str, int] = {}
        self.visited_step: dict[str, int] = {}  # viewpoint -> last visit decision step (0-based)
        self.stop_prob: dict[str, float] = {}  # viewpoint -> stop probability at its last visit
        self._w = np.zeros((0, 0))  # [K, K] edge weights, inf = no edge
        self._dist: np.ndarray | None = None
        self._next: np.ndarray | None = None
        self._hops: np.ndarray | None = None

    def _add_node(self, vp: str) -> int:
        if vp not in self.index:
            self.index[vp] = len(self.nodes)
            self.nodes.append(vp)
            k = len(self.nodes)
            w = np.full((k, k), np.inf)
            w[: k - 1, : k - 1] = self._w
            w[k - 1, k - 1] = 0.0
            self._w = w
            self._dist = None
        return self.index[vp]

    def observe(self, vp: str, step: int, candidates: list[str], cand_dist_m) -> None:
        """Standing at `vp` at decision `step` (0-based): add it and its candidate edges to the map."""
        i = self._add_node(vp)
        self.visited_step[vp] = step
        for cvp, d in zip(candidates, cand_dist_m, strict=True):
            j = self._add_node(cvp)
            if self._w[i, j] > d:
                self._w[i, j] = self._w[j, i] = float(d)
                self._dist = None

    def _floyd(self) -> None:
        k = len(self.nodes)
        d = self._w.copy()
        nxt = np.where(np.isfinite(d), np.arange(k)[None, :], -1)
        hops = np.where(np.isfinite(d), 1, 0) - np.eye(k, dtype=np.int64)
        for m in range(k):
            via = d[:, m : m + 1] + d[m : m + 1, :]
            better = via < d
            d = np.where(better, via, d)
            nxt = np.where(better, nxt[:, m : m + 1], nxt)
            hops = np.where(better, hops[:, m : m + 1] + hops[m : m + 1, :], hops)
        self._dist, self._next, self._hops = d, nxt, hops

    @property
    def distances(self) -> np.ndarray:
        """[K, K] partial-graph shortest-path metres."""
        if self._dist is None:
            self._floyd()
        return self._dist

    def path(self, a: str, b: str) -> list[str]:
        """Viewpoints after `a` up to and including `b` along the partial-graph shortest path."""
        if self._dist is None:
            self._floyd()
        i, j = self.index[a], self.index[b]
        out = []
        while i != j:
            i = int(self._next[i, j])
            if i < 0:
                raise ValueError(f"no partial-graph path {a} -> {b}")
            out.append(self.nodes[i])
        return out

    def hops(self, a: str) -> np.ndarray:
        """[K] number of edges on the shortest path from `a` to every node."""
        if self._dist is None:
            self._floyd()
        assert self._hops is not None
        return self._hops[self.index[a]]
