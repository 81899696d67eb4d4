"""The navigation graph of one scan: included viewpoints, `unobstructed` edges, geodesic distances.

Follows the official R2R evaluation (`load_nav_graphs` in the R2R/DUET code): an undirected graph whose edges join
`unobstructed` pairs of `included` viewpoints, weighted by the 3-D Euclidean distance between camera centres (no
height correction). All-pairs geodesic distances are computed once per scan (Floyd–Warshall in numpy, exact
minima) and cached as an array; explicit shortest paths come from networkx Dijkstra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import networkx as nx
import numpy as np

from pipeline.r2r.connectivity import Connectivity


@dataclass(frozen=True, eq=False)
class NavGraph:
    scan: str
    viewpoints: tuple[str, ...]  # included viewpoints, file order
    positions: np.ndarray  # [N, 3] float64 camera centres
    neighbours: tuple[tuple[int, ...], ...]  # directed, as MatterSim sees them: own `unobstructed` list, file order
    excluded: frozenset[str] = field(default_factory=frozenset)  # viewpoints present in the file but not included
    heights: np.ndarray | None = None  # [N] camera height above floor
    rotations: np.ndarray | None = None  # [N, 3, 3] camera-to-world rotations (MatterSim turns the skybox by them)

    @cached_property
    def index(self) -> dict[str, int]:
        return {vp: i for i, vp in enumerate(self.viewpoints)}

    @cached_property
    def nx_graph(self) -> nx.Graph:
        g = nx.Graph()
        g.add_nodes_from(range(len(self.viewpoints)))
        for i, js in enumerate(self.neighbours):
            for j in js:
                g.add_edge(i, j, weight=float(np.linalg.norm(self.positions[i] - self.positions[j])))
        return g

    @cached_property
    def adjacency(self) -> frozenset[tuple[int, int]]:
        """Undirected edges as (i, j) pairs in both orders."""
        return frozenset((i, j) for i, j in self.nx_graph.edges) | frozenset((j, i) for i, j in self.nx_graph.edges)

    @cached_property
    def distances(self) -> np.ndarray:
        """[N, N] float64 geodesic metres (inf between disconnected components)."""
        return all_pairs_geodesic(len(self.viewpoints), self.nx_graph)

    def has(self, viewpoint: str) -> bool:
        return viewpoint in self.index

    def is_adjacent(self, a: str, b: str) -> bool:
        return (self.index[a], self.index[b]) in self.adjacency

    def distance(self, a: str, b: str) -> float:
        return float(self.distances[self.index[a], self.index[b]])

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoints from a to b inclusive along a geodesic (networkx Dijkstra, as the official code)."""
        nodes = nx.dijkstra_path(self.nx_graph, self.index[a], self.index[b], weight="weight")
        return [self.viewpoints[i] for i in nodes]


def all_pairs_geodesic(n: int, g: nx.Graph) -> np.ndarray:
    """Floyd–Warshall over the weighted adjacency; O(n^3) vectorised, a few ms for a 350-node scan."""
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    for i, j, w in g.edges(data="weight"):
        d[i, j] = d[j, i] = min(d[i, j], w)
    for k in range(n):
        np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :], out=d)
    return d


def build_graph(conn: Connectivity) -> NavGraph:
    """Keep included viewpoints; a viewpoint's neighbours are its own `unobstructed` included viewpoints."""
    keep = [i for i in range(len(conn.image_ids)) if conn.included[i]]
    new_index = {old: new for new, old in enumerate(keep)}
    neighbours = tuple(
        tuple(new_index[j] for j in np.flatnonzero(conn.unobstructed[i]) if j != i and conn.included[j]) for i in keep
    )
    return NavGraph(
        scan=conn.scan,
        viewpoints=tuple(conn.image_ids[i] for i in keep),
        positions=conn.positions[keep],
        neighbours=neighbours,
        excluded=frozenset(conn.image_ids[i] for i in range(len(conn.image_ids)) if not conn.included[i]),
        heights=conn.heights[keep],
        rotations=None if conn.rotations is None else conn.rotations[keep],
    )
