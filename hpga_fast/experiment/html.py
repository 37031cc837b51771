"""A grid's results as one static HTML page: ``report GRID --html=DIR`` writes
``DIR/<grid>.html`` with its plots in ``DIR/plots/``.

The page is the markdown report (:func:`hpga_fast.experiment.report.render`: the paper-layout
table with the paper's numbers in brackets, the success-vs-epoch table and plot, the η sweep,
the layout ablation) turned into HTML, plus a MET plot (ours beside the paper's per row) and,
per cell, the success and failure videos kept with its record (:func:`keep_cell_videos`). Videos
are linked, not copied, by paths relative to the page, so the page works from the folder it
was written to (open it in a browser; nothing is fetched from the network).

Where a cell's videos live: ``<records>/<grid>/videos/<cell>_success.mp4`` and
``..._failure.mp4``; the experiment runner calls :func:`keep_cell_videos` with the result (or
eval JSON) of a cell's final evaluation to put them there.
"""

from __future__ import annotations

import html
import os
import re
import shutil
import statistics
from pathlib import Path

from hpga_fast.atomic import atomic_path, atomic_write
from hpga_fast.experiment.grid import Grid
from hpga_fast.profile.paper import paper_met

__all__ = ["cell_videos", "keep_cell_videos", "write_html", "OUTCOMES"]

OUTCOMES = ("success", "failure")


def _video_dir(records_dir: Path, grid_name: str) -> Path:
    return Path(records_dir) / grid_name / "videos"


def cell_videos(records_dir: Path, grid_name: str, cell_id: str) -> dict[str, Path]:
    """The kept videos of a cell that exist: ``{"success": path, "failure": path}`` (either
    may be absent)."""
    d = _video_dir(records_dir, grid_name)
    found = {o: d / f"{cell_id}_{o}.mp4" for o in OUTCOMES}
    return {o: p for o, p in found.items() if p.is_file()}


def keep_cell_videos(result: Path | dict, records_dir: Path, grid_name: str, cell_id: str
                     ) -> dict[str, Path]:
    """Copy one success and one failure video of a cell's evaluation beside its record.

    ``result``: the JSON ``eval --out`` (or ``train`` with ``eval.video``) wrote, or the dict
    :func:`hpga_fast.eval.run_rollouts` returned for ``video=N, video_dir=DIR`` (what the
    runner's ``eval_fn`` gets); the videos are picked by :func:`hpga_fast.eval.pick_videos`.
    Returns the kept paths by outcome; a kept video of the same name is replaced (the cell was
    evaluated again).
    """
    from hpga_fast.eval import pick_videos

    d = _video_dir(records_dir, grid_name)
    kept = {}
    for outcome, src in pick_videos(result).items():
        if src is None:
            continue
        d.mkdir(parents=True, exist_ok=True)
        dest = d / f"{cell_id}_{outcome}.mp4"
        with atomic_path(dest) as tmp:
            shutil.copyfile(src, tmp)
        kept[outcome] = dest
    return kept


def _met_plot(path: Path, grid: Grid, records: dict, clean_met=None) -> bool:
    """Bars of MET per row label, ours beside the paper's; False when no record has MET.
    ``clean_met`` (:class:`~hpga_fast.experiment.report.CleanMet`): each network's MET alone on
    its card instead of the records'."""
    from hpga_fast.experiment.report import _row_label, _rows

    rows = []
    for net, cond, var in _rows(grid):
        if clean_met is not None:
            m = clean_met.met_s.get(net)
            mets = [m] if m is not None else []
        else:
            mets = [records[c.id]["met_s"] for c in grid.cells
                    if (c.network, c.condition, c.variant.name) == (net, cond, var)
                    and c.id in records and records[c.id].get("met_s") is not None]
        if mets:
            rows.append((_row_label(net, cond, var), statistics.fmean(mets), paper_met(net, cond)))
    if not rows:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 0.5 + 0.45 * len(rows)))
    ys = range(len(rows))
    ax.barh([y + 0.2 for y in ys], [r[1] for r in rows], height=0.4, label="ours")
    ax.barh([y - 0.2 for y in ys], [r[2] or 0 for r in rows], height=0.4,
            label="paper (RTX 4090)")
    ax.set_yticks(list(ys), [r[0] for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("MET, s/epoch")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return True


def _inline(text: str) -> str:
    """Escape, then ``code`` and **bold** of the markdown report."""
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_to_html(md: str) -> str:
    """The subset :func:`render` writes: ``###`` headings, pipe tables, images, paragraphs."""
    out: list[str] = []
    lines = md.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            head = _cells(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            out.append("<table>\n<thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head)
                       + "</tr></thead>\n<tbody>")
            for r in rows:
                out.append("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>")
            out.append("</tbody>\n</table>")
            continue
        img = re.fullmatch(r"!\[([^\]]*)\]\(([^)]+)\)", line.strip())
        if line.startswith("### "):
            out.append(f"<h1>{_inline(line[4:])}</h1>")
        elif img:
            out.append(f'<p><img alt="{html.escape(img[1])}" src="{html.escape(img[2])}"></p>')
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
        i += 1
    return "\n".join(out)


_STYLE = """body{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;
font-size:13px}th{background:#eee}code{background:#f4f4f4}img{max-width:100%}
.cell{display:inline-block;vertical-align:top;margin:0 1em 1em 0}video{width:256px}"""


# Each video element records whether it loaded (its size) or failed, so that a headless
# browser's DOM dump shows it (tests/test_html_report.py).
_MARK_LOADED = """<script>
const mark = (v) => {
  v.dataset.loaded = v.videoWidth + "x" + v.videoHeight + "@" + v.duration.toFixed(2);
};
for (const v of document.querySelectorAll("video")) {
  if (v.error) v.dataset.loaded = "error";
  else if (v.readyState >= 1) mark(v);  // loaded before this script ran
  v.addEventListener("loadedmetadata", () => mark(v));
  v.addEventListener("error", () => { v.dataset.loaded = "error"; });
}
</script>"""


def _videos_section(grid: Grid, records_dir: Path, page_dir: Path) -> str:
    out = ["<h2>Rollout videos</h2>",
           "<p>One success and one failure of each cell's final evaluation (agentview; top "
           "band: step, chunk, seed or success; yellow: the policy's chunk boundaries).</p>"]
    n = 0
    for c in grid.cells:
        vids = cell_videos(records_dir, grid.name, c.id)
        if not vids:
            continue
        n += 1
        out.append(f'<div class="cell" id="cell-{html.escape(c.id)}"><p><code>'
                   f'{html.escape(c.id)}</code></p>')
        for outcome, p in vids.items():
            src = html.escape(os.path.relpath(p, page_dir))
            out.append(f'<figure><video controls muted preload="auto" src="{src}" '
                       f'data-outcome="{outcome}"></video><figcaption>{outcome}</figcaption>'
                       "</figure>")
        out.append("</div>")
    if not n:
        out.append("<p>No cell has videos yet.</p>")
    return "\n".join(out)


def write_html(grid: Grid, records: dict[str, dict], out_dir: Path,
               records_dir: Path, clean_met=None) -> Path:
    """Write ``out_dir/<grid>.html`` (and its PNGs under ``out_dir/plots/``); returns the
    page's path."""
    from hpga_fast.experiment.report import render

    out_dir = Path(out_dir).resolve()
    plots = out_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    md = render(grid, records, plots=plots, link_dir=out_dir, records_dir=str(records_dir),
                clean_met=clean_met)
    body = [markdown_to_html(md)]
    met_png = plots / f"{grid.name}-met.png"
    if _met_plot(met_png, grid, records, clean_met):
        body += ["<h2>MET</h2>", f'<p><img alt="MET" src="plots/{met_png.name}"></p>']
    body.append(_videos_section(grid, Path(records_dir), out_dir))
    body.append(_MARK_LOADED)
    page = out_dir / f"{grid.name}.html"
    atomic_write(page, "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
                 f"<title>{html.escape(grid.name)}</title><style>{_STYLE}</style></head>\n"
                 "<body>\n" + "\n".join(body) + "\n</body></html>\n")
    return page
