"""What a demo-world candidate view shows, as labels and as text: the pre-training targets of the tiny VLM and the
ground truth of the grounding score.

A candidate view (scan, viewpoint, view index) is labelled with where its candidates lead (the room type of the
target viewpoint, "doorway" plus the room beyond it, or "stairs") and the objects it shows (object ids hit by a
coarse grid of rays through the view, the renderer's own caster, so a label is never something the pixels lack).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import NamedTuple

from pipeline.demo.geometry import cast
from pipeline.demo.render import DemoRenderer, camera_rays
from pipeline.r2r.candidates import view_heading_elevation, viewpoint_candidates
from pipeline.r2r.datadir import DataDir

GRID = (24, 18)  # rays per view (width, height) for the object labels
MIN_HITS = 4  # an object counts as shown when it covers at least this many rays (~1% of the view)
MAX_OBJECTS = 3


class Leads(NamedTuple):
    kind: str  # "room" | "doorway" | "stairs"
    room: str  # room type: of the target (room), of the room beyond the door (doorway), "" otherwise

    def phrase(self) -> str:
        if self.kind == "stairs":
            return "the stairs"
        if self.kind == "doorway":
            return f"a doorway to the {self.room}" if self.room else "a doorway"
        return f"the {self.room}"

    def words(self) -> set[str]:
        """What a text may name to refer to this destination (grounding)."""
        return {
            w
            for w in (self.room, "doorway" if self.kind == "doorway" else "", "stairs" if self.kind == "stairs" else "")
            if w
        }


class ViewLabels(NamedTuple):
    scan: str
    viewpoint: str
    view_index: int
    leads: tuple[Leads, ...]  # one per distinct destination of the candidates seen in this view
    objects: tuple[str, ...]  # "colour type", most visible first

    def caption(self) -> str:
        where = " and ".join(lead.phrase() for lead in self.leads)
        return f"This way leads to {where}. {self.objects_text()}"

    def objects_text(self) -> str:
        if not self.objects:
            return "I see no furniture."
        names = [f"a {o}" for o in self.objects]
        listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
        return f"I can see {listed}."

    def where_text(self) -> str:
        return "To " + " and ".join(lead.phrase() for lead in self.leads) + "."

    def facts(self) -> tuple[str, ...]:
        """Each thing the view shows as an instruction would name it ("the kitchen", "the red table"): the texts the
        tiny VLM's view latents are aligned with (`pipeline.tuning.tiny_pretrain.alignment_loss`)."""
        return tuple(lead.phrase() for lead in self.leads) + tuple(f"the {o}" for o in self.objects)


class DemoLabeller:
    """Labels of demo-world views, from the world files of a data dir written by `navgpt2 demo-world`."""

    def __init__(self, data_dir: str | Path) -> None:
        self.data = DataDir(data_dir)
        self.renderer = DemoRenderer(data_dir)

    def world(self, scan: str) -> dict:
        return self.renderer.world(scan)[0]

    def leads_to(self, scan: str, from_vp: str, to_vp: str) -> Leads:
        w = self.world(scan)
        vps = {v["id"]: v for v in w["viewpoints"]}
        src, dst = vps[from_vp], vps[to_vp]
        if dst["stairs"]:
            return Leads("stairs", "")
        if dst["room"] is not None:
            return Leads("room", w["rooms"][dst["room"]]["type"])
        here = (
            {src["room"]}
            if src["room"] is not None
            else set(w["doors"][src["door"]]["rooms"])
            if src["door"] is not None
            else set()
        )
        beyond = [r for r in w["doors"][dst["door"]]["rooms"] if r not in here]
        return Leads("doorway", w["rooms"][beyond[0]]["type"] if len(beyond) == 1 else "")

    def objects_in_view(self, scan: str, viewpoint: str, view_index: int) -> tuple[str, ...]:
        w = self.world(scan)
        heading, elevation = view_heading_elevation(view_index)
        local, _ = self.renderer.local_scene(scan, viewpoint)
        eye = self.renderer.world(scan)[2][viewpoint]
        _, _, ids = cast(local, eye, camera_rays(heading, elevation, *GRID))
        counts = Counter(int(i) for i in ids[ids >= 0])
        shown = sorted((i for i, n in counts.items() if n >= MIN_HITS), key=lambda i: (-counts[i], i))
        return tuple(f"{w['objects'][i]['colour']} {w['objects'][i]['type']}" for i in shown[:MAX_OBJECTS])

    def view_labels(self, scan: str, viewpoint: str) -> list[ViewLabels]:
        """One entry per distinct candidate view of the viewpoint (view index order)."""
        by_view: dict[int, list[str]] = {}
        for c in viewpoint_candidates(self.data.graph(scan), viewpoint):
            by_view.setdefault(c.view_index, []).append(c.viewpoint)
        out = []
        for ix in sorted(by_view):
            leads = list(dict.fromkeys(self.leads_to(scan, viewpoint, t) for t in by_view[ix]))
            out.append(ViewLabels(scan, viewpoint, ix, tuple(leads), self.objects_in_view(scan, viewpoint, ix)))
        return out

    def split_labels(self, split: str) -> list[ViewLabels]:
        """Every distinct candidate view of every house the split uses (extraction's order)."""
        scans = sorted({ep.scan for ep in self.data.episodes(split)})
        return [lab for scan in scans for vp in self.data.graph(scan).viewpoints for lab in self.view_labels(scan, vp)]

    def target_words(self, scan: str, from_vp: str, to_vp: str) -> set[str]:
        """Words that ground the step `from_vp` -> `to_vp` (a candidate of `from_vp`): the destination's room type
        (or doorway / stairs) and the type of each object shown in the view the candidate is seen in."""
        cand = next((c for c in viewpoint_candidates(self.data.graph(scan), from_vp) if c.viewpoint == to_vp), None)
        if cand is None:
            raise ValueError(f"{to_vp} is not a candidate of {scan}_{from_vp}")
        words = self.leads_to(scan, from_vp, to_vp).words()
        return words | {name.split(" ", 1)[1] for name in self.objects_in_view(scan, from_vp, cand.view_index)}
