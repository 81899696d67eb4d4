"""PNG previews of a demo world: floor plans with a sample path, and contact sheets of the 36 views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.demo.render import DemoRenderer
from pipeline.r2r.candidates import view_heading_elevation


def _plan(ax, world: dict, conn: list[dict], episode: dict | None, level: int) -> None:
    from matplotlib.patches import Circle, Rectangle

    z_lo, z_hi = level * 3.0, level * 3.0 + 3.0
    rooms = {r["id"] for r in world["rooms"] if r["level"] == level or r["type"] == "stairs"}
    for room in world["rooms"]:
        if room["id"] not in rooms:
            continue
        x0, y0, x1, y1 = room["rect"]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=np.array(room["wall_rgb"]) / 255, ec="k", lw=1))
        ax.text((x0 + x1) / 2, y1 - 0.4, room["type"], ha="center", fontsize=7)
    for d in world["doors"]:
        if z_lo <= d["z"][0] < z_hi:
            sx0, sy0, sx1, sy1 = d["segment"]
            ax.plot([sx0, sx1], [sy0, sy1], color="white", lw=3)
    for o in world["objects"]:
        if o["room"] not in rooms:
            continue
        c, s = o["center"], o["size"]
        rgb = np.array(o["rgb"]) / 255
        if o["shape"] == "cylinder":
            ax.add_patch(Circle((c[0], c[1]), min(s[:2]) / 2, fc=rgb, ec="k", lw=0.5))
        else:
            ax.add_patch(Rectangle((c[0] - s[0] / 2, c[1] - s[1] / 2), s[0], s[1], fc=rgb, ec="k", lw=0.5))
        ax.text(c[0], c[1], o["type"], fontsize=4, ha="center")
    on_level = {r["image_id"] for r in conn if z_lo - 0.1 <= r["pose"][11] - 1.5 <= z_hi}
    pos = {r["image_id"]: (r["pose"][3], r["pose"][7]) for r in conn}
    ids = [r["image_id"] for r in conn]
    for r in conn:
        for j, ok in enumerate(r["unobstructed"]):
            if ok and r["image_id"] in on_level and ids[j] in on_level:
                a, b = pos[r["image_id"]], pos[ids[j]]
                ax.plot([a[0], b[0]], [a[1], b[1]], color="0.3", lw=0.4)
    xy = np.array([pos[v] for v in on_level]).reshape(-1, 2)
    ax.scatter(xy[:, 0], xy[:, 1], s=5, c="k", zorder=3)
    if episode is not None and episode["path"][0] in on_level:
        p = np.array([pos[v] for v in episode["path"]])
        ax.plot(p[:, 0], p[:, 1], color="red", lw=2, zorder=4)
        ax.scatter(p[:1, 0], p[:1, 1], s=30, c="lime", zorder=5)
        h = episode["heading"]
        ax.arrow(p[0, 0], p[0, 1], 0.8 * np.sin(h), 0.8 * np.cos(h), color="lime", width=0.05, zorder=5)
    ax.set_title(f"level {level}", fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale()


def _wrap(text: str, width: int = 110) -> str:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return "\n".join([*lines, cur])


def write_previews(data_dir: str | Path, out: str | Path, n_houses: int = 3) -> list[Path]:
    """Floor plan and a 36-view contact sheet (3 x 12) of the sample path's first viewpoints, per house."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data_dir, out = Path(data_dir), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    renderer = DemoRenderer(data_dir)
    scans = (data_dir / "connectivity" / "scans.txt").read_text().split()[:n_houses]
    episodes = []
    for split in ("train", "val_unseen", "test"):
        episodes += json.loads((data_dir / "annotations" / f"R2R_{split}.json").read_text())
    written = []
    for scan in scans:
        world = json.loads((data_dir / "world" / f"{scan}.json").read_text())
        conn = json.loads((data_dir / "connectivity" / f"{scan}_connectivity.json").read_text())
        ep = next((e for e in episodes if e["scan"] == scan and len(e["path"]) > 1), None)
        levels = world.get("levels", 1)
        fig, axes = plt.subplots(1, levels, figsize=(8 * levels, 7), squeeze=False)
        for level in range(levels):
            _plan(axes[0, level], world, conn, ep, level)
        if ep:
            fig.suptitle(_wrap(ep["instructions"][0]), fontsize=9)
        path = out / f"{scan}_plan.png"
        _save(fig, path, dpi=130)
        written.append(path)
        vps = ep["path"][:3] if ep else [conn[0]["image_id"]]
        fig, axes = plt.subplots(3 * len(vps), 12, figsize=(18, 1.2 * 3 * len(vps)))
        for k, vp in enumerate(vps):
            for ix in range(36):
                h, e = view_heading_elevation(ix)
                a = axes[3 * k + 2 - ix // 12, ix % 12]
                a.imshow(renderer.render(scan, vp, h, e, 224, 168))
                a.set_xticks([])
                a.set_yticks([])
                if ix // 12 == 1:
                    a.set_title(f"vp{k} {ix}", fontsize=6)
        if ep:
            fig.suptitle(_wrap(ep["instructions"][0], 160), fontsize=8)
        path = out / f"{scan}_views.png"
        _save(fig, path, dpi=80)
        written.append(path)
    return written


def _save(fig, path: Path, dpi: int) -> None:
    """PNG written atomically, to a regular file only (`atomic_write_bytes`)."""
    import io

    import matplotlib.pyplot as plt

    from pipeline.common.jsonio import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
