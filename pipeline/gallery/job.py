"""`navgpt2 visualize`: read one or more predictions files, score them on a split, and write a gallery directory:

    OUT/index.html            every episode's picture with filters, sorting and counts (static, inline JS)
    OUT/gallery.json          what was shown: split, data dir, each file's label, path and sha256, per-episode
                              metrics (`pipeline.r2r.scoring`), the marker of this command's output
    OUT/episodes/ID.png       the episode's picture (`pipeline.gallery.maps`)
    OUT/episodes/ID.html      with --views: the view from each step of every route (`pipeline.gallery.views`)

The episodes are those of the split that every file predicts, in split order (`--limit N`: the first N). The
directory is written beside OUT and swapped in whole (`replace_dir`); only a new or empty directory or an
earlier gallery is replaced.
"""

from __future__ import annotations

import hashlib
import io
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.common.errors import InputError, check_int
from pipeline.common.filenames import safe_stem
from pipeline.common.jsonio import atomic_write_bytes, atomic_write_json
from pipeline.gallery.episodes import MAX_AGENTS, EpisodeView, agent_labels, episode_view
from pipeline.r2r.annotations import require_ground_truth
from pipeline.r2r.datadir import DataDir

MARKER = "gallery.json"
SCHEMA = "navgpt2-gallery/1"


@dataclass(frozen=True)
class VisualizeConfig:
    predictions: tuple[Path, ...]  # one predictions file per agent, legend order (A, B, ...)
    split: str  # annotation split the files predict
    data_dir: Path  # R2R-layout data dir
    out: Path  # gallery directory to write
    limit: int = 0  # the first N episodes every file predicts (0 = all)
    views: str | None = None  # per-step thumbnails from this image source ('demo', a view-image dir), or none

    def __post_init__(self) -> None:
        if not self.predictions:
            raise InputError("--predictions", "give at least one predictions file")
        if len(self.predictions) > MAX_AGENTS:
            raise InputError(
                "--predictions", f"at most {MAX_AGENTS} files (one colour each), got {len(self.predictions)}"
            )
        seen: dict[Path, Path] = {}
        for p in self.predictions:
            key = Path(p).resolve()
            if key in seen:
                raise InputError(p, "is given twice as --predictions; give each file once")
            seen[key] = p
        check_int(self.limit, "--limit", "limit", 0)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_views(cfg: VisualizeConfig, data: DataDir) -> tuple[list[EpisodeView], list[str], list[dict]]:
    """Episode views of the episodes every file predicts, the agents' labels, and their aggregate metrics."""
    from pipeline.r2r.predictions import read_predictions
    from pipeline.r2r.scoring import score_trajectories

    episodes = data.episodes(cfg.split)
    require_ground_truth(episodes, data.annotation_path(cfg.split), use="visualized")
    routes = [read_predictions(p, episodes, data.graph, allow_partial=True)[0] for p in cfg.predictions]
    common = [ep for ep in episodes if all(ep.instr_id in r for r in routes)]
    if not common:
        raise InputError(
            cfg.predictions[0], f"no episode of split {cfg.split!r} is predicted by every --predictions file"
        )
    if cfg.limit:
        common = common[: cfg.limit]
    reports = [
        score_trajectories(cfg.split, {ep.instr_id: r[ep.instr_id] for ep in common}, common, data) for r in routes
    ]
    labels = agent_labels(cfg.predictions)
    views = [
        episode_view(ep, labels, [r[ep.instr_id] for r in routes], [rep.per_episode[ep.instr_id] for rep in reports])
        for ep in common
    ]
    return views, labels, [rep.metrics for rep in reports]


def visualize(cfg: VisualizeConfig) -> str:
    """Write the gallery; returns a one-paragraph summary (episodes, pictures per second, the index path)."""
    from pipeline.vlm.backbone_dir import check_out_dir, replace_dir

    data = DataDir(cfg.data_dir)
    check_out_dir(cfg.out, MARKER, [cfg.data_dir, *cfg.predictions])
    views, labels, aggregates = load_views(cfg, data)
    step_views = None
    if cfg.views is not None:
        from pipeline.gallery.views import StepViews
        from pipeline.store.units import make_source

        step_views = StepViews(make_source(cfg.views, cfg.data_dir))
        first = views[0]
        step_views.route(data.graph(first.scan), first.reference[:1])  # a features-only source fails here, up front
    t0 = time.perf_counter()
    replace_dir(cfg.out, lambda tmp: _write(tmp, cfg, data, views, labels, aggregates, step_views), MARKER)
    dt = time.perf_counter() - t0
    return (
        f"{len(views)} episodes of {cfg.split}, {len(labels)} agent{'s' if len(labels) > 1 else ''}: "
        f"{cfg.out / 'index.html'} "
        f"({dt:.1f} s, {len(views) / dt:.1f} episodes/s)"
    )


def _write(tmp: Path, cfg, data: DataDir, views, labels, aggregates, step_views) -> None:
    from PIL import Image

    from pipeline.gallery.html import index_page, steps_page
    from pipeline.gallery.maps import MapPainter

    painter = MapPainter()
    stems = [safe_stem(v.instr_id) for v in views]
    pictures = [f"episodes/{s}.png" for s in stems]
    pages: list[str | None] = [None] * len(views)
    widths = [0] * len(views)
    for i in sorted(range(len(views)), key=lambda i: views[i].scan):  # one scan's figures are reused in a row
        view, graph = views[i], data.graph(views[i].scan)
        png = painter.png(view, graph)
        widths[i] = Image.open(io.BytesIO(png)).size[0]
        atomic_write_bytes(tmp / pictures[i], png)
        if step_views is not None:
            strips = [("reference route", step_views.route(graph, view.reference))]
            strips += [
                (f"{chr(65 + k)}: {a.label}", step_views.route(graph, a.route)) for k, a in enumerate(view.agents)
            ]
            pages[i] = f"episodes/{stems[i]}.html"
            atomic_write_bytes(tmp / pages[i], steps_page(view, f"{stems[i]}.png", strips).encode())
    title = f"{cfg.split}: {len(views)} episodes"
    sources = [str(p) for p in cfg.predictions]
    atomic_write_bytes(
        tmp / "index.html", index_page(title, labels, sources, aggregates, views, pictures, widths, pages).encode()
    )
    atomic_write_json(
        tmp / MARKER,
        {
            "schema": SCHEMA,
            "split": cfg.split,
            "data_dir": str(cfg.data_dir),
            "agents": [
                {"label": lab, "path": str(p), "sha256": _sha256(Path(p)), "metrics": agg}
                for lab, p, agg in zip(labels, cfg.predictions, aggregates, strict=True)
            ],
            "episodes": {
                v.instr_id: {"picture": pic, "per_agent": [a.metrics for a in v.agents]}
                for v, pic in zip(views, pictures, strict=True)
            },
        },
    )
