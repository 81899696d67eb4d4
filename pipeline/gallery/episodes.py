"""What one gallery episode shows: the reference route, each agent's route, its metrics and where it leaves the
reference; the agents' names and colours. Pure functions of plain data."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

# Okabe & Ito (2008), "Color Universal Design": distinguishable with every common colour-vision deficiency.
# The reference route is black; the agents take these in order, each with its own line style as well.
REFERENCE_COLOUR = "#000000"
AGENT_COLOURS = ("#0072B2", "#E69F00", "#CC79A7", "#009E73", "#D55E00", "#56B4E9")
AGENT_STYLES = ("-", "--", "-.", ":", "-", "--")
MAX_AGENTS = len(AGENT_COLOURS)


class Divergence(NamedTuple):
    """Where a route first stops following the reference: after `steps` moves along it, at `viewpoint`."""

    steps: int  # moves shared with the reference before the routes part
    viewpoint: str  # the last viewpoint both routes share
    kind: str  # "leaves" (takes another edge) | "stops short" (ends on the reference) | "goes past" (beyond the goal)


def _moves(seq: Sequence[str]) -> list[str]:
    """The viewpoints with consecutive repeats (turning in place) dropped."""
    return [v for i, v in enumerate(seq) if i == 0 or v != seq[i - 1]]


def first_divergence(route: Sequence[str], reference: Sequence[str]) -> Divergence | None:
    """Where `route` first differs from `reference` (repeats dropped from both), or None where it follows it
    exactly; both start at the same viewpoint (the predictions reader checks it)."""
    a, b = _moves(route), _moves(reference)
    k = 0
    while k < min(len(a), len(b)) and a[k] == b[k]:
        k += 1
    if k == len(a) == len(b):
        return None
    if k == 0:
        raise ValueError(f"routes start at different viewpoints: {a[0]} and {b[0]}")
    kind = "stops short" if k == len(a) else "goes past" if k == len(b) else "leaves"
    return Divergence(k - 1, a[k - 1], kind)


def describe(div: Divergence | None) -> str:
    """One short phrase for the picture and the gallery."""
    if div is None:
        return "follows the reference exactly"
    if div.kind == "stops short":
        return "stops on the reference, short of its end"
    if div.kind == "goes past":
        return "goes on past the reference's end"
    if div.steps == 0:
        return "leaves the reference at the start"
    return f"leaves the reference after {div.steps} move{'s' if div.steps > 1 else ''}"


def agent_labels(paths: Sequence[Path]) -> list[str]:
    """A short, distinct name per predictions file: its file name, with as many parent folders as it takes to
    tell files of the same name apart (`a/run/val_predictions.json`, `b/run/...` -> `a/run/...`, `b/run/...`)."""
    parts = [Path(p).resolve().parts for p in paths]
    depth = [1] * len(paths)
    while True:
        names = ["/".join(p[-d:]) for p, d in zip(parts, depth, strict=True)]
        clash = [i for i, n in enumerate(names) if names.count(n) > 1 and depth[i] < len(parts[i])]
        if not clash:
            return names
        for i in clash:
            depth[i] += 1


@dataclass(frozen=True)
class AgentRoute:
    """One agent's route in one episode."""

    label: str  # legend name (`agent_labels`)
    colour: str
    style: str  # matplotlib line style
    route: tuple[str, ...]  # viewpoints, repeats kept
    metrics: dict[str, float]  # `pipeline.r2r.metrics.episode_metrics` (SR etc. as fractions)
    divergence: Divergence | None


@dataclass(frozen=True)
class EpisodeView:
    """Everything one picture and one gallery card show."""

    instr_id: str
    scan: str
    instruction: str
    reference: tuple[str, ...]
    agents: tuple[AgentRoute, ...]

    @property
    def disagree(self) -> bool:
        """Whether the agents differ in success (one reaches the goal, another does not)."""
        return len({a.metrics["SR"] for a in self.agents}) > 1


def episode_view(ep, labels: Sequence[str], routes: Sequence[Sequence[str]], metrics: Sequence[dict]) -> EpisodeView:
    """The view of episode `ep` (a `pipeline.r2r.annotations.Episode`) for agents given in legend order."""
    agents = tuple(
        AgentRoute(label, AGENT_COLOURS[i], AGENT_STYLES[i], tuple(r), dict(m), first_divergence(r, ep.path))
        for i, (label, r, m) in enumerate(zip(labels, routes, metrics, strict=True))
    )
    return EpisodeView(ep.instr_id, ep.scan, ep.instruction, tuple(ep.path), agents)
