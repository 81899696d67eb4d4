"""Top-down episode pictures: one panel per floor the routes touch, the instruction and legend beside them.

Each panel shows the navigation graph of one floor (`pipeline.r2r.floors`) in grey, edges to another floor
(stairs) as dotted stubs; the reference route as a wide translucent black band; each agent's route in its own
colour-blind-safe colour and line style, shifted a few points so routes along the same edges stay visible side
by side; the start (star), the goal (square) with the 3 m success radius (dashed; success is measured along the
graph, so the circle is a guide), each agent's stop (circle) and where it first leaves the reference (X).

Speed: a figure with its floors' graph drawn is kept per (scan, floors) and reused: an episode adds its routes,
is saved, and removes them again (`MapPainter`).
"""

from __future__ import annotations

import io
import textwrap
from collections import OrderedDict
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from PIL import Image

from pipeline.gallery.episodes import REFERENCE_COLOUR, EpisodeView, describe
from pipeline.r2r.floors import floor_of
from pipeline.r2r.graph import NavGraph
from pipeline.r2r.metrics import SUCCESS_M

PANEL_IN = 4.6  # inches per floor panel
TEXT_IN = 3.8  # inches of the instruction and legend column
HEIGHT_IN = 4.8  # picture height for up to two agents
AGENT_IN = 0.5  # more height per agent past two (each takes three lines of the key)


def picture_height_in(n_agents: int) -> float:
    return HEIGHT_IN + AGENT_IN * max(0, n_agents - 2)


ZOOM_PAD_M = 3.5  # metres shown around the routes of an episode
ZOOM_MIN_M = 12.0  # the least width and height a panel shows (metres)
SHIFT_PT = 2.2  # points between neighbouring agents' routes


def _agent_shift(i: int, n: int) -> tuple[float, float]:
    """Offset in points of agent i of n: centred on the reference, along the (1, -1) diagonal."""
    s = SHIFT_PT * (i - (n - 1) / 2)
    return s, -s


def floors_touched(view: EpisodeView, graph: NavGraph, floor: np.ndarray) -> tuple[int, ...]:
    """Sorted floor indices of every viewpoint of the reference and the agents' routes."""
    vps = set(view.reference).union(*(a.route for a in view.agents))
    return tuple(sorted({int(floor[graph.index[v]]) for v in vps}))


def runs_on_floor(route: Sequence[int], floor: np.ndarray, f: int) -> list[list[int]]:
    """The route (viewpoint indices) cut into polylines of its moves that touch floor f (a stair move appears
    on both of its floors); a route that stays at one viewpoint of floor f is one one-point run."""
    runs: list[list[int]] = []
    if len(route) == 1 or all(a == b for a, b in zip(route[:-1], route[1:], strict=True)):
        return [[route[0]]] if floor[route[0]] == f else []
    cur: list[int] = []
    for a, b in zip(route[:-1], route[1:], strict=True):
        if floor[a] == f or floor[b] == f:
            if not cur:
                cur = [a]
            cur.append(b)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    return runs


def fit_limits(lo: np.ndarray, hi: np.ndarray, box_aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """Limits holding [lo, hi] (metres, x and y), widened about their centre to `box_aspect` (height / width of the
    panel), so that one metre is as long in x as in y and the panel is filled."""
    centre, span = (lo + hi) / 2, np.maximum(hi - lo, 1e-6)
    if span[1] / span[0] < box_aspect:
        span = np.array([span[0], span[0] * box_aspect])
    else:
        span = np.array([span[1] / box_aspect, span[1]])
    return centre - span / 2, centre + span / 2


class _Canvas:
    """One figure: a panel per floor with the graph drawn, and the text column; `scratch` holds the artists of
    the episode being drawn."""

    def __init__(
        self, graph: NavGraph, levels: np.ndarray, floor: np.ndarray, floors: tuple[int, ...], dpi: int, height: float
    ):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure

        n = len(floors)
        self.fig = Figure(figsize=(PANEL_IN * n + TEXT_IN, height), dpi=dpi)
        self.agg = FigureCanvasAgg(self.fig)
        grid = self.fig.add_gridspec(1, n + 1, width_ratios=[PANEL_IN] * n + [TEXT_IN], wspace=0.06)
        self.fig.subplots_adjust(left=0.01, right=0.99, top=0.94, bottom=0.01)
        xy = graph.positions[:, :2]
        edges = np.array(sorted(graph.nx_graph.edges), dtype=int).reshape(-1, 2)
        self.panels = {}
        for k, f in enumerate(floors):
            ax = self.fig.add_subplot(grid[0, k])
            on = floor == f
            same = edges[on[edges[:, 0]] & on[edges[:, 1]]]
            cross = edges[on[edges[:, 0]] ^ on[edges[:, 1]]]
            ax.add_collection(LineCollection(xy[same], colors="0.78", linewidths=0.8, zorder=1))
            ax.add_collection(LineCollection(xy[cross], colors="0.6", linewidths=0.8, linestyles=":", zorder=1))
            ax.scatter(xy[on, 0], xy[on, 1], s=7, c="0.55", linewidths=0, zorder=2)
            ax.set_aspect("equal", adjustable="box")
            ax.set_autoscale_on(False)
            ax.set_xticks([])
            ax.set_yticks([])
            name = f"floor {f + 1} of {len(levels)}" if len(levels) > 1 else "the only floor"
            ax.set_title(f"{name} (floor at z = {round(float(levels[f]), 1) + 0.0:+.1f} m)", fontsize=8)
            self.panels[f] = ax
        box = self.panels[floors[0]].get_position(original=True)
        self.box_aspect = (box.height * height) / (box.width * (PANEL_IN * n + TEXT_IN))
        self.text_ax = self.fig.add_subplot(grid[0, n])
        self.text_ax.set_axis_off()
        self.scratch: list = []

    def zoom(self, f: int, points: np.ndarray) -> None:
        """Show the floor-f panel around `points` [P, 2] (metres): `ZOOM_PAD_M` around them, at least `ZOOM_MIN_M`."""
        lo, hi = points.min(axis=0) - ZOOM_PAD_M, points.max(axis=0) + ZOOM_PAD_M
        grow = np.maximum(ZOOM_MIN_M - (hi - lo), 0) / 2
        lo, hi = fit_limits(lo - grow, hi + grow, self.box_aspect)
        self.panels[f].set_xlim(lo[0], hi[0])
        self.panels[f].set_ylim(lo[1], hi[1])

    def text_origin_px(self) -> tuple[float, float]:
        """The text column's top-left corner in pixels from the picture's top-left."""
        box = self.text_ax.get_position(original=True)
        w, h = self.agg.get_width_height()
        return box.x0 * w, (1 - box.y1) * h

    def clear(self) -> None:
        for artist in self.scratch:
            artist.remove()
        self.scratch = []


class MapPainter:
    """PNG bytes of episode pictures; keeps up to `cache` figures (per scan and set of floors) for reuse."""

    def __init__(self, dpi: int = 100, cache: int = 8) -> None:
        self.dpi, self.cache = dpi, cache
        self._floors: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._canvases: OrderedDict[tuple[str, tuple[int, ...]], _Canvas] = OrderedDict()

    def floors(self, graph: NavGraph) -> tuple[np.ndarray, np.ndarray]:
        """(levels, floor per viewpoint) of a scan, computed once."""
        if graph.scan not in self._floors:
            self._floors[graph.scan] = floor_of(graph)
        return self._floors[graph.scan]

    def _canvas(self, graph: NavGraph, floors: tuple[int, ...], n_agents: int) -> _Canvas:
        key = (graph.scan, floors, n_agents)
        if key in self._canvases:
            self._canvases.move_to_end(key)
            return self._canvases[key]
        levels, floor = self.floors(graph)
        canvas = self._canvases[key] = _Canvas(graph, levels, floor, floors, self.dpi, picture_height_in(n_agents))
        while len(self._canvases) > self.cache:  # cache=0: a new figure per picture
            self._canvases.popitem(last=False)
        return canvas

    def png(self, view: EpisodeView, graph: NavGraph) -> bytes:
        """The episode's picture as PNG bytes."""
        _, floor = self.floors(graph)
        canvas = self._canvas(graph, floors_touched(view, graph, floor), len(view.agents))
        try:
            _draw_routes(canvas, view, graph, floor)
            texts = _draw_key(canvas, view)
            canvas.agg.draw()
            img = Image.fromarray(np.asarray(canvas.agg.buffer_rgba())[..., :3])
            _paint_texts(img, texts, canvas.text_origin_px(), self.dpi)
            buf = io.BytesIO()
            img.save(buf, format="png")
            return buf.getvalue()
        finally:
            canvas.clear()


def _floor_changes(route: Sequence[int], floor: np.ndarray) -> list[tuple[int, int, str]]:
    """(panel floor, viewpoint index, label) for each move of the route between floors: on the floor it leaves,
    "to floor N" at the viewpoint it goes to; on the floor it reaches, "from floor N" at the one it left."""
    out = []
    for a, b in zip(route[:-1], route[1:], strict=True):
        if floor[a] != floor[b]:
            out += [(int(floor[a]), b, f"to floor {floor[b] + 1}"), (int(floor[b]), a, f"from floor {floor[a] + 1}")]
    return out


def _draw_routes(canvas: _Canvas, view: EpisodeView, graph: NavGraph, floor: np.ndarray) -> None:
    from matplotlib.patches import Circle
    from matplotlib.transforms import offset_copy

    xy = graph.positions[:, :2]
    idx = graph.index
    ref = [idx[v] for v in view.reference]
    routes = [[idx[v] for v in a.route] for a in view.agents]
    add = canvas.scratch.append
    n = len(view.agents)
    for f, ax in canvas.panels.items():
        runs = [runs_on_floor(r, floor, f) for r in [ref, *routes]]
        points = [xy[run] for rs in runs for run in rs]
        if floor[ref[-1]] == f and len(ref) > 1:
            points.append(xy[ref[-1]] + SUCCESS_M * np.array([[-1.0, -1.0], [1.0, 1.0]]))
        canvas.zoom(f, np.concatenate(points))
        for run in runs[0]:
            p = xy[run]
            add(
                ax.plot(p[:, 0], p[:, 1], color=REFERENCE_COLOUR, lw=7, alpha=0.22, solid_capstyle="round", zorder=3)[0]
            )
        for i, (agent, agent_runs) in enumerate(zip(view.agents, runs[1:], strict=True)):
            dx, dy = _agent_shift(i, n)
            shifted = offset_copy(ax.transData, fig=canvas.fig, x=dx, y=dy, units="points")
            for run in agent_runs:
                p = xy[run]
                add(
                    ax.plot(p[:, 0], p[:, 1], color=agent.colour, ls=agent.style, lw=1.9, transform=shifted, zorder=4)[
                        0
                    ]
                )
                mid, d = (p[1:] + p[:-1]) / 2, p[1:] - p[:-1]
                d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
                if len(mid):  # an arrowhead halfway along each move: which way the agent went
                    add(ax.quiver(mid[:, 0], mid[:, 1], d[:, 0], d[:, 1], color=agent.colour, pivot="mid",
                                  angles="xy", units="dots", scale_units="dots", scale=1 / 7, width=1.6,
                                  headwidth=5, headlength=5, headaxislength=4.5, transform=shifted, zorder=5))  # fmt: skip
            end = routes[i][-1]
            if floor[end] == f:
                add(
                    ax.scatter(
                        *xy[end], s=46, c=agent.colour, edgecolors="k", linewidths=0.8, transform=shifted, zorder=6
                    )
                )
            if agent.divergence is not None and agent.divergence.kind == "leaves":
                at = idx[agent.divergence.viewpoint]
                if floor[at] == f:
                    add(ax.scatter(*xy[at], s=70, marker="X", c=agent.colour, edgecolors="k", linewidths=0.6,
                                   transform=shifted, zorder=7))  # fmt: skip
        start, goal = ref[0], ref[-1]
        if floor[start] == f:
            add(ax.scatter(*xy[start], s=190, marker="*", c="white", edgecolors="k", linewidths=1.1, zorder=8))
        if floor[goal] == f and len(ref) > 1:
            add(ax.scatter(*xy[goal], s=70, marker="s", c="white", edgecolors="k", linewidths=1.4, zorder=5))
            add(ax.add_patch(Circle(xy[goal], SUCCESS_M, fill=False, ec="k", ls="--", lw=0.9, zorder=3)))
    labels = dict.fromkeys(c for r in [ref, *routes] for c in _floor_changes(r, floor))
    for f, at, text in labels:
        if f in canvas.panels:
            add(canvas.panels[f].annotate(text, xy[at], xytext=(5, -10), textcoords="offset points", fontsize=7,
                                          color="0.25", zorder=9))  # fmt: skip


LINE_PT = 9.5  # points per line of the key (7 pt text)


class TextItem(NamedTuple):
    """Text of the text column: lines from (x, y) points right of and below its top-left corner."""

    x_pt: float
    y_pt: float  # top of the first line
    lines: tuple[str, ...]
    size_pt: float
    bold: bool = False


def _draw_key(canvas: _Canvas, view: EpisodeView) -> list[TextItem]:
    """Draw the key's sample lines and markers; return the column's texts (title, the wrapped instruction, each
    key row's label) for `_paint_texts`. Laid out by hand in points from the column's top-left corner, and the
    text drawn by Pillow: matplotlib's text layout and glyph rendering cost more than the rest of the picture."""
    from matplotlib.lines import Line2D
    from matplotlib.transforms import Affine2D, ScaledTranslation

    ax, add = canvas.text_ax, canvas.scratch.append
    pts = Affine2D().scale(1 / 72, -1 / 72) + canvas.fig.dpi_scale_trans + ScaledTranslation(0, 1, ax.transAxes)
    instruction = tuple(textwrap.wrap(view.instruction, 55)) or ("",)
    texts = [
        TextItem(0, 0, (f"episode {view.instr_id}, scan {view.scan}",), 9, bold=True),
        TextItem(0, 16, instruction, 8),
    ]
    y = 16 + len(instruction) * 8 * TEXT_LEADING + 12
    rows: list[tuple[dict, tuple[str, ...]]] = [
        ({"color": REFERENCE_COLOUR, "lw": 7, "alpha": 0.22}, ("reference route",))
    ]
    for k, a in enumerate(view.agents):
        m, name = a.metrics, f"{chr(65 + k)}: {a.label}"
        if not m:  # a split without reference routes (R2R test): nothing to score or to leave
            rows.append(({"color": a.colour, "ls": a.style, "lw": 1.9}, (name, "not scored: no reference route")))
            continue
        outcome = "success" if m["SR"] else "fail"
        rows.append(
            ({"color": a.colour, "ls": a.style, "lw": 1.9},
             (name, f"{outcome}, stops {m['NE']:.1f} m from the goal, SPL {m['SPL']:.2f};", describe(a.divergence)))
        )  # fmt: skip
    rows += [
        ({"ls": "", "marker": "*", "ms": 11, "mfc": "white", "mec": "k"}, ("start",)),
        ({"ls": "", "marker": "s", "ms": 7, "mfc": "white", "mec": "k"}, (f"goal, {SUCCESS_M:.0f} m success radius",)),
        ({"ls": "", "marker": "o", "ms": 7, "mfc": "0.5", "mec": "k"}, ("where the agent stops",)),
        ({"ls": "", "marker": "X", "ms": 8, "mfc": "0.5", "mec": "k"}, ("where it leaves the reference",)),
    ]
    for style, lines in rows:
        height = LINE_PT * len(lines)
        xs = [2, 24] if style.get("ls", "-") else [13]
        add(ax.add_line(Line2D(xs, [y + height / 2] * len(xs), transform=pts, **style)))
        texts.append(TextItem(32, y + (height - len(lines) * 7 * TEXT_LEADING) / 2, lines, 7))
        y += height + 5
    return texts


TEXT_LEADING = 1.2  # line height / font size
_FONTS = {}


def _font(size_px: int, bold: bool):
    from matplotlib import font_manager
    from PIL import ImageFont

    key = (size_px, bold)
    if key not in _FONTS:
        path = font_manager.findfont(
            font_manager.FontProperties(family="DejaVu Sans", weight="bold" if bold else "normal")
        )
        _FONTS[key] = ImageFont.truetype(path, size_px)
    return _FONTS[key]


def _paint_texts(img, texts: Sequence[TextItem], origin_px: tuple[float, float], dpi: int) -> None:
    """Draw `texts` onto the picture (a PIL image) in DejaVu Sans, matplotlib's default font."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(img)
    px = dpi / 72
    for t in texts:
        font = _font(max(1, round(t.size_pt * px)), t.bold)
        for k, line in enumerate(t.lines):
            x = origin_px[0] + t.x_pt * px
            y = origin_px[1] + (t.y_pt + k * t.size_pt * TEXT_LEADING) * px
            draw.text((x, y), line, fill=(0, 0, 0), font=font, anchor="la")
