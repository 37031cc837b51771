"""``report GRID --html=DIR`` (issue 39): one static page with the paper-layout table, the
plots and each cell's kept videos; opened in headless Chromium where Debian's ``chromium`` is
installed (CI does not install it: its structure is checked there, the browser check runs on
machines that have it)."""

from __future__ import annotations

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml

from hpga_fast.experiment.cli import main
from hpga_fast.experiment.grid import load_grid
from hpga_fast.experiment.html import cell_videos, keep_cell_videos
from hpga_fast.experiment.records import record_path, write_record


class _Page(HTMLParser):
    """The tables (rows of cell texts), images and videos of a page."""

    def __init__(self):
        super().__init__()
        self.tables, self.imgs, self.videos, self._cell = [], [], [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""
        elif tag == "img":
            self.imgs.append(a["src"])
        elif tag == "video":
            self.videos.append(a)

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def _mp4(path: Path, n: int = 8, size: int = 64) -> None:
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(str(path), (size, size), fps=20, macro_block_size=16,
                                    ffmpeg_log_level="error")
    w.send(None)
    for i in range(n):
        w.send(np.full((size, size, 3), 20 * i, np.uint8))
    w.close()


@pytest.fixture
def page(tmp_path: Path) -> tuple[Path, Path, object]:
    """A two-cell grid with records, a curve, and videos kept from a fake evaluation."""
    gpath = tmp_path / "tinyhtml.yaml"
    gpath.write_text(yaml.safe_dump({
        "description": "two tiny cells", "preset": "tiny",
        "cells": [{"task": "lift", "network": "unet"}, {"task": "lift", "network": "hpga_u"}],
        "eval": {"rollouts": 2, "curve_every": 1},
    }, sort_keys=False))
    grid = load_grid(str(gpath))
    recs = tmp_path / "records"
    for k, c in enumerate(grid.cells):
        write_record(record_path(recs, grid.name, c.id), {
            "cell": c.id, "success": 0.5 + 0.25 * k, "met_s": 1.5 + k, "card": "cpu",
            "epochs": 2, "git_commit": "abc", "torch": "2.x", "n_rollouts": 2,
            "curve": [{"epoch": 1, "success": 0.25}, {"epoch": 2, "success": 0.5 + 0.25 * k}],
        })
    ev_dir = tmp_path / "eval"
    (ev_dir / "eval_videos").mkdir(parents=True)
    for name in ("seed1_failure.mp4", "seed2_success.mp4"):
        _mp4(ev_dir / "eval_videos" / name)
    outcomes = [
        {"seed": 1, "success": False, "video": "seed1_failure.mp4"},
        {"seed": 2, "success": True, "video": "seed2_success.mp4"},
        {"seed": 3, "success": False},
    ]
    (ev_dir / "eval.json").write_text(json.dumps({"video_dir": "eval_videos",
                                                  "outcomes": outcomes}))
    kept = keep_cell_videos(ev_dir / "eval.json", recs, grid.name, grid.cells[0].id)
    assert sorted(kept) == ["failure", "success"]
    assert cell_videos(recs, grid.name, grid.cells[0].id) == kept
    # the runner's form: run_rollouts' result, video_dir as it was passed; one failure only
    res = {"video_dir": str(ev_dir / "eval_videos"), "outcomes": outcomes[:1] + outcomes[2:]}
    kept = keep_cell_videos(res, recs, grid.name, grid.cells[1].id)
    assert sorted(kept) == ["failure"] and kept["failure"].name.endswith("_failure.mp4")
    out = tmp_path / "site"
    assert main(["report", str(gpath), f"--out-dir={recs}", f"--html={out}"]) == 0
    return out / f"{grid.name}.html", recs, grid


def test_html_page_has_the_paper_table_plots_and_videos(page):
    from hpga_fast.envs.video import read_video

    path, _, grid = page
    p = _Page()
    p.feed(path.read_text())
    table = p.tables[0]
    assert table[0] == ["network", "lift", "MET s/epoch"]
    rows = {r[0]: r[1:] for r in table[1:]}
    # ours beside the paper's: Lift U-Net 0.54, MET 3.12 s on the paper's RTX 4090
    assert rows["U-Net (State)"] == ["0.50 @2ep [0.54]", "1.50 (cpu) [3.12]"]
    assert rows["hPGA-U (State)"][0].startswith("0.75 @2ep [")
    imgs = sorted(p.imgs)
    assert imgs == ["plots/tinyhtml-lift-curve.png", "plots/tinyhtml-met.png"]
    assert all((path.parent / i).stat().st_size > 1000 for i in imgs)
    assert [v["data-outcome"] for v in p.videos] == ["success", "failure", "failure"]
    for v in p.videos:
        frames, size = read_video(path.parent / v["src"])
        assert frames.shape == (8, 64, 64, 3) and size == (64, 64)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_page_renders_in_headless_chromium(page):
    # no skip where it is missing: .ci/run installs it (Debian's chromium), as a user would
    assert _chromium() is not None, "headless Chromium is needed: apt-get install chromium"
    path, _, _ = page
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
           "--allow-file-access-from-files", "--virtual-time-budget=10000", "--dump-dom",
           path.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    p = _Page()
    p.feed(dom)
    assert p.tables and p.tables[0][0] == ["network", "lift", "MET s/epoch"]
    # every video element loaded its file: 64x64, 8 frames at 20 fps = 0.40 s
    assert [v.get("data-loaded") for v in p.videos] == ["64x64@0.40"] * 3, p.videos
