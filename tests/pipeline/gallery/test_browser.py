"""The gallery in a real headless browser (Debian's chromium; `make browser` installs it): open index.html with a
filter in the URL fragment, read the counts and the cards it shows, take a screenshot. Skips loudly without it."""

import re
import shutil
import subprocess

import numpy as np
import pytest
from gallery_world import write_world
from PIL import Image
from typer.testing import CliRunner

from cli import app

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium not found on PATH; `make browser` installs it"),
]


def _chromium(url: str, *args: str) -> str:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=5000"]
    r = subprocess.run([*cmd, *args, url], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.fixture(scope="module")
def index(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser")
    data, a, b = write_world(root)
    out = root / "gallery"
    args = ["visualize", "--predictions", a, "--predictions", b, "--split", "val", "--data-dir", data, "--out", out]
    r = CliRunner().invoke(app, list(map(str, args)))
    assert r.exit_code == 0, r.output
    return out / "index.html"


def _state(index, fragment: str) -> dict:
    dom = _chromium(f"{index.as_uri()}#{fragment}", "--dump-dom")
    counts = {k: int(v) for k, v in re.findall(r'<b id="(shown|total|n-failed|n-succeeded|n-disagree)">(\d+)</b>', dom)}
    cards = re.findall(r'<div class="card" id="ep-([^"]+)"[^>]*?( hidden="")?>', dom)
    return {**counts, "visible": [c for c, hidden in cards if not hidden]}


def test_filters_show_the_counts_and_the_cards_they_promise(index):
    # B fails 1_0 only; A succeeds everywhere, so they disagree on 1_0
    assert _state(index, "agent=B&filter=failed") == {
        "shown": 1, "total": 3, "n-failed": 1, "n-succeeded": 2, "n-disagree": 1, "visible": ["1_0"]
    }  # fmt: skip
    assert _state(index, "agent=B&filter=succeeded")["visible"] == ["1_1", "2_0"]
    assert _state(index, "agent=A&filter=failed")["shown"] == 0
    assert _state(index, "filter=disagree")["visible"] == ["1_0"]


def test_sorting_by_a_metric_orders_the_cards(index):
    # B's NE: 1_0 7.0 m, 1_1 2.0 m, 2_0 2.0 m (ties keep the split order)
    assert _state(index, "agent=B&sort=NE&order=asc")["visible"] == ["1_1", "2_0", "1_0"]
    assert _state(index, "agent=B&sort=NE&order=desc")["visible"] == ["1_0", "1_1", "2_0"]


def test_a_screenshot_of_a_filtered_gallery(index, tmp_path):
    shot = tmp_path / "gallery.png"
    _chromium(f"{index.as_uri()}#agent=B&filter=succeeded", f"--screenshot={shot}", "--window-size=1200,900")
    img = np.asarray(Image.open(shot).convert("L"))
    assert img.shape == (900, 1200)
    assert img.std() > 10  # a page, not a blank
