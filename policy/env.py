"""The navigation environment over cached latents: R2R episodes on the scan graphs, observations from the store.

No simulator: candidates come from `pipeline.r2r.candidates` (MatterSim + DUET geometry) and each candidate's
visual input is the cached latent of the view in which it is seen. The agent starts at the R2R heading snapped
to the nearest 30 deg (elevation 0); after a move it faces the view in which the target was seen from the
previous viewpoint (DUET `make_equiv_action`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.common.errors import InputError
from pipeline.r2r.annotations import Episode
from pipeline.r2r.candidates import Candidate, snap_to_view, view_heading_elevation, viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.graph import NavGraph
from pipeline.store.latents import LatentStore
from policy.byte_cache import ByteCache
from policy.graph_map import GraphMap
from policy.match import text_units, view_units

UNIT_CACHE_BYTES = 256 << 20  # per cache of NavEnv: the views' and the instructions' unit vectors


@dataclass
class EpisodeState:
    episode: Episode
    graph: NavGraph
    viewpoint: str
    view_index: int  # the view the agent faces
    path: list[str]  # every viewpoint visited, hops included
    views: list[int] = field(default_factory=list)  # the view faced on arrival at each `path` entry
    gmap: GraphMap = field(default_factory=GraphMap)
    done: bool = False

    @property
    def heading_rad(self) -> float:
        return view_heading_elevation(self.view_index)[0]

    @property
    def elevation_rad(self) -> float:
        return view_heading_elevation(self.view_index)[1]


class NavEnv:
    """Episodes of one data dir read through one latent store; `blind` zeroes every view latent. With `joint`
    (a `policy.joint.JointEncoder`, `--latents joint`) the policy reads latents of the joint prompt computed at
    each decision instead of the store's; the store still keys the views."""

    def __init__(
        self,
        data: DataDir,
        store: LatentStore,
        *,
        blind: bool = False,
        cache_bytes: int = UNIT_CACHE_BYTES,
        joint=None,
    ) -> None:
        self.data = data
        self.store = store
        self.blind = blind
        self.joint = joint
        self._cands: dict[tuple[str, str], tuple[list[Candidate], np.ndarray]] = {}
        # the match features' unit vectors, bounded (`policy.byte_cache`: 318 MB of views and 6.9 GB of R2R train
        # instructions at XL width otherwise): store row -> [d]; (instr_id, window) -> [L, d]
        self._unit_views = ByteCache(cache_bytes)
        self._unit_text = ByteCache(cache_bytes)

    def candidates(self, scan: str, vp: str) -> tuple[list[Candidate], np.ndarray]:
        """The candidates of a viewpoint and the store rows of their views ([C] int64)."""
        key = (scan, vp)
        hit = self._cands.get(key)
        if hit is None:
            cands = viewpoint_candidates(self.data.graph(scan), vp)
            try:
                rows = np.array([self.store.view_row[(scan, vp, c.view_index)] for c in cands], dtype=np.int64)
            except KeyError:
                raise InputError(
                    self.store.path,
                    f"no view latents for scan {scan} viewpoint {vp}; extract a split that covers this scan",
                ) from None
            hit = self._cands[key] = (cands, rows)
        return hit

    def reset(self, episodes: list[Episode]) -> list[EpisodeState]:
        states = []
        for ep in episodes:
            g = self.data.graph(ep.scan)
            view = snap_to_view(ep.heading_rad, 0.0)
            states.append(EpisodeState(ep, g, ep.start, view, [ep.start], [view]))
        return states

    def view_latents(self, rows: np.ndarray) -> np.ndarray:
        """[n, 32, d] float16 latents (zeros when blind)."""
        if self.blind:
            return np.zeros((len(rows), 32, self.store.d_model), dtype=np.float16)
        return self.store.view_latents(rows)

    def unit_views(self, rows: np.ndarray) -> np.ndarray:
        """[n, d] float32 unit vectors of the views' latents pooled over their 32 tokens (zeros when blind),
        cached per store row: the view side of `policy.match`."""
        if not len(rows):
            return np.zeros((0, self.store.d_model), dtype=np.float32)
        keys = [int(r) for r in rows]
        missing = sorted({r for r in keys if r not in self._unit_views})
        fresh = {}
        if missing:
            pooled = view_units(self.view_latents(np.asarray(missing)))
            fresh = {r: v.copy() for r, v in zip(missing, pooled, strict=True)}  # own rows: nbytes is what is kept
        out = np.stack([fresh[r] if r in fresh else self._unit_views.lookup(r) for r in keys])
        for r, v in fresh.items():
            self._unit_views.put(r, v)
        return out

    def unit_instruction(self, ep: Episode, window: int = 1) -> np.ndarray:
        """[L, d] float32 unit vectors of the instruction's token latents, each first averaged with its neighbours
        over `window` tokens (`policy.match.phrase_means`), cached per instruction."""
        return self._unit_text.get(
            (ep.instr_id, window),
            lambda: text_units(self.store.instruction_latents(ep.instr_id, ep.instruction), window),
        )

    def move(self, st: EpisodeState, target: str) -> None:
        """Walk to `target` along the partial-graph shortest path, recording every hop; after each hop face the
        view in which it was seen from the previous viewpoint (kept unchanged if that edge is one-way)."""
        prev = st.viewpoint
        for hop in st.gmap.path(st.viewpoint, target):
            cands, _ = self.candidates(st.episode.scan, prev)
            st.view_index = next((c.view_index for c in cands if c.viewpoint == hop), st.view_index)
            st.path.append(hop)
            st.views.append(st.view_index)
            prev = hop
        st.viewpoint = target

    def instruction_latents(self, episodes: list[Episode]) -> list[np.ndarray]:
        """[L_i, d] float16 per episode."""
        return [self.store.instruction_latents(ep.instr_id, ep.instruction) for ep in episodes]


def expert_action(st: EpisodeState, node_ids: list[str]) -> int:
    """DUET `_teacher_action`: 0 (STOP) at the goal, else the unvisited node v minimising d(cur, v) + d(v, goal),
    both geodesics on the full graph.

    `node_ids` are the graph-batch nodes after STOP (index k -> batch node k + 1); the first index wins ties.
    """
    goal = st.episode.goal
    if st.viewpoint == goal:
        return 0
    g = st.graph
    d = g.distances
    cur, gi = g.index[st.viewpoint], g.index[goal]
    best, best_d = -1, np.inf
    for k, vp in enumerate(node_ids):
        if vp in st.gmap.visited_step:
            continue
        j = g.index[vp]
        c = d[cur, j] + d[j, gi]
        if c < best_d:
            best, best_d = k + 1, c
    return best if best > 0 else 0
