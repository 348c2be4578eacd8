"""The static leaderboard site (``fblin-gym leaderboard --html DIR``).

The site is the leaderboard pages of :func:`~fblin_gym.benchmark.leaderboard.render` (the
overview, one page per task and the suite page) as HTML, with what a Markdown page can
only link to shown in place:

* every table is sortable (click a header; a second click reverses the order) and holds
  the same rows and figures as the Markdown table it is made from;
* under each entry's provenance: the figures of each of its records (drawn by
  :mod:`fblin_gym.viz.site`: distortion spectra before and after; the sine test as a time
  plot of its last period where the record has a sine-test trace
  (:mod:`fblin_gym.benchmark.traces`, copied into ``traces/`` and linked), else its
  figures as bars, labelled so; a robustness record's plants), a link to the record JSON
  (copied into ``results/``) and the record itself, spectra left out, in a collapsible
  block;
* the learning curves of a task (``curves/<task>.png`` beside the pages) and the suite's
  performance profiles as pictures.

The site needs no server and no network: every page, picture, style sheet and script is a
file under the site folder (a small sort script of the package, no CDN), and links leaving
the site (to the repository's docs) are shown as text with the path.  Every file is written
atomically.  This module makes no figure (matplotlib lives in :mod:`fblin_gym.viz`): the
caller passes the figures it drew (``fblin-gym leaderboard --html`` does both).
"""

from __future__ import annotations

import html
import json
import re
import urllib.parse
from collections.abc import Mapping
from importlib import resources
from pathlib import Path

from .._atomic import atomic_output
from .leaderboard import (
    CURVES_DIR,
    SUITE_PAGE,
    SUITE_PROFILE,
    curve_link,
    group_rows,
    page_name,
    render,
)
from .traces import trace_name

__all__ = ["ASSETS", "INDEX", "html_name", "markdown_to_html", "site_pages", "write_site"]

INDEX = "index.html"
"""The site's front page (the leaderboard overview, ``README.md``)."""

ASSETS = ("site.css", "sort.js")
"""The style sheet and sort script every page loads (files of ``fblin_gym/data/site``)."""

_FIGURE_TITLES = {"spectra": "distortion spectra, before (open loop) and after (the agent)",
                  "sine": "sine test, last period: y against y_ref, and the input u (time plot)",
                  "sine_bars": "sine test: the record's figures (no time trace of this record; "
                               "fblin-gym leaderboard --sine-traces makes one)",
                  "plants": "D_tot per perturbed plant"}
TRACES = "traces/"
"""The site folder of the records' sine-test traces (JSON, ``fblin_gym.sine_trace``)."""


def html_name(page: str) -> str:
    """The site file of a page: ``README.md`` → ``index.html``, ``X.md`` → ``X.html``."""
    return INDEX if page == "README.md" else f"{Path(page).stem}.html"


def _markdown():
    from markdown_it import MarkdownIt

    # raw HTML on: the pages' own <code> and anchors (every record value is escaped by
    # the renderer before it reaches the Markdown)
    return MarkdownIt("commonmark", {"html": True}).enable("table")


def markdown_to_html(text: str) -> str:
    """A leaderboard page's Markdown as an HTML fragment (CommonMark with tables)."""
    return _markdown().render(text)


_LINK = re.compile(r'<a href="([^"]*)">(.*?)</a>', re.S)


def _relink(body: str, pages: set[str], local) -> str:
    """Links to other pages → their ``.html``; links leaving the site → text."""

    def fix(m):
        href, text = html.unescape(m.group(1)), m.group(2)
        parts = urllib.parse.urlsplit(href)
        if parts.scheme or parts.netloc:
            return m.group(0)  # an absolute address: a link the reader chooses to follow
        path = urllib.parse.unquote(parts.path)
        if not path:
            return m.group(0)  # an anchor on the same page
        if path in pages:
            new = html_name(path) + (f"#{parts.fragment}" if parts.fragment else "")
            return f'<a href="{html.escape(new, quote=True)}">{text}</a>'
        if local(path):
            return m.group(0)
        repo = path[3:] if path.startswith("../") else path
        return f'<span class="offsite" title="{html.escape(repo, quote=True)}">{text}</span>'

    return _LINK.sub(fix, body)


_HEADING = re.compile(r"<h([1-6])>(.*?)</h\1>", re.S)


def _heading_ids(body: str) -> str:
    """Give headings the ids GitHub gives them, which the pages' links use.

    ``## Columns`` → ``columns``; a repeated one gets ``-1``, ``-2``, ….
    """
    seen: dict[str, int] = {}

    def add(m):
        text = html.unescape(re.sub(r"<[^>]+>", "", m.group(2))).strip().lower()
        slug = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        ident = slug if n == 0 else f"{slug}-{n}"
        level = m.group(1)
        return f'<h{level} id="{html.escape(ident, quote=True)}">{m.group(2)}</h{level}>'

    return _HEADING.sub(add, body)


def _slim_record(record: Mapping) -> str:
    return json.dumps({k: v for k, v in record.items() if k != "spectra"}, indent=1,
                      default=str, ensure_ascii=False)


def _entry_block(row, figures: Mapping[str, Mapping[str, str]],
                 traces: Mapping[str, str]) -> str:
    """Figures and record of every record of a row (shown under its provenance)."""
    out = ['<div class="entry-records">']
    for fname, rec in zip(row.files, row.records, strict=True):
        seed = (rec.get("training") or {}).get("seed")
        head = html.escape(fname) + (f" (training seed {html.escape(str(seed))})"
                                     if seed is not None else "")
        out.append(f'<section class="record" data-record="{html.escape(fname, quote=True)}">')
        out.append(f"<h4>{head}</h4>")
        figs = figures.get(fname) or {}
        for kind, src in figs.items():
            title = _FIGURE_TITLES.get(kind, kind)
            out.append(f'<figure class="{html.escape(kind, quote=True)}"><img src="'
                       f'{html.escape(urllib.parse.quote(src), quote=True)}" alt="'
                       f'{html.escape(title, quote=True)}: {html.escape(fname, quote=True)}"'
                       f'><figcaption>{html.escape(title)}</figcaption>'
                       "</figure>")
        if not figs:
            out.append("<p>This record holds no spectra and no sine test to draw.</p>")
        trace = traces.get(fname)
        if trace is not None:
            thref = html.escape(TRACES + urllib.parse.quote(trace), quote=True)
            out.append(f'<p>Sine-test trace: <a href="{thref}">{html.escape(trace)}</a> '
                       "(JSON, <code>fblin_gym.sine_trace</code>)</p>")
        if rec.get("kind") == "robustness":
            out.append("<p>A robustness record stores the figures of each perturbed plant, "
                       "not its spectra: every figure of the table is the worst plant's.</p>")
        href = html.escape("results/" + urllib.parse.quote(fname), quote=True)
        out.append(f'<p>Record: <a href="{href}">{html.escape(fname)}</a> (JSON, '
                   f'<code>fblin_gym.result</code>)</p>')
        out.append(f"<details><summary>the record (spectra left out)</summary><pre>"
                   f"{html.escape(_slim_record(rec))}</pre></details>")
        out.append("</section>")
    out.append("</div>")
    return "\n".join(out)


def _add_entries(body: str, rows, figures, traces) -> str:
    """Each row's records block at the end of its provenance section."""
    marks = [(body.find(f'<a id="{r.anchor}"></a>'), r) for r in rows]
    marks = sorted((i, r) for i, r in marks if i >= 0) if marks else []
    if not marks:
        return body
    pieces, prev = [body[:marks[0][0]]], marks[0][0]
    for k, (i, r) in enumerate(marks):
        end = marks[k + 1][0] if k + 1 < len(marks) else len(body)
        pieces.append(body[i:end] + _entry_block(r, figures, traces) + "\n")
        prev = end
    return "".join(pieces) + body[prev:]


_PICTURE = re.compile(rf'<a href="((?:{re.escape(CURVES_DIR)}/[^"]+|'
                      rf'{re.escape(Path(SUITE_PROFILE).stem)})\.png)">')


def _add_pictures(body: str) -> str:
    """A picture under each paragraph that links a learning-curve or profile PNG."""

    def show(m):
        para = m.group(0)
        srcs = re.findall(_PICTURE, para)
        figs = "".join(f'<figure class="picture"><img src="{s}" alt="{s}"></figure>'
                       for s in dict.fromkeys(srcs))
        return para + figs

    return re.sub(r"<p>.*?</p>", show, body, flags=re.S)


def _page(title: str, body: str, nav: list[tuple[str, str]], current: str) -> str:
    here = ' aria-current="page"'
    links = " ".join(
        f'<a href="{html.escape(href, quote=True)}"{here if href == current else ""}>'
        f"{html.escape(text)}</a>" for text, href in nav)
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{title}</title>",
        '<link rel="icon" href="data:,">',
        *(f'<link rel="stylesheet" href="{a}">' for a in ASSETS if a.endswith(".css")),
        *(f'<script src="{a}" defer></script>' for a in ASSETS if a.endswith(".js")),
        "</head>", "<body>", f'<nav class="site">{links}</nav>', "<main>", body, "</main>",
        '<footer>Generated by <code>fblin-gym leaderboard --html</code> from the result '
        'records in <a href="results/">results/</a>; sort a table by clicking a header.'
        "</footer>", "</body>", "</html>", ""])


def site_pages(records: Mapping[str, Mapping], site_dir, figures: Mapping | None = None,
               traces: Mapping[str, str] | None = None) -> dict[str, str]:
    """The site's HTML pages.

    Parameters
    ----------
    records : dict
        File name → validated result record
        (:func:`~fblin_gym.benchmark.leaderboard.load_records`).
    site_dir : str or Path
        The site folder: a task's learning curves (``curves/<task>.png``) and the suite's
        ``suite_profile.png`` are shown if they lie there.
    figures : dict, optional
        Record file name → figure kind → the picture's path relative to the site folder.
    traces : dict, optional
        Record file name → the file name of its sine-test trace in the site's ``traces/``.

    Returns
    -------
    dict
        Site file name (``index.html``, ``<task>.html``, ``suite.html``) → HTML text.
    """
    figures, traces = figures or {}, traces or {}
    site_dir = Path(site_dir)
    pages = render(records)
    rows = group_rows(records)
    names = set(pages)
    nav = [("overview", INDEX)]
    nav += [(Path(p).stem, html_name(p)) for p in pages if p not in ("README.md", SUITE_PAGE)]
    nav.append(("suite", html_name(SUITE_PAGE)))
    by_page: dict[str, list] = {}
    for r in rows:
        by_page.setdefault(page_name(r.env_id), []).append(r)
    records_dir = "results/"

    def local(path: str) -> bool:
        return (path.startswith(records_dir) and Path(path).name in records) \
            or path == records_dir or (path.startswith(f"{CURVES_DIR}/")
                                       and (site_dir / path).is_file()) \
            or (path == SUITE_PROFILE and (site_dir / path).is_file())

    out = {}
    for name, text in pages.items():
        text = curve_link(text, name, site_dir)
        body = markdown_to_html(text)
        body = _heading_ids(_relink(body, names, local))
        body = body.replace("<table>", '<table class="sortable">')
        body = _add_entries(body, by_page.get(name, []), figures, traces)
        body = _add_pictures(body)
        first = text.splitlines()[0].lstrip("# ").strip() if text else name
        out[html_name(name)] = _page(html.escape(html.unescape(first.replace("\\", ""))),
                                     body, nav, html_name(name))
    return out


def _copy(src: Path, dst: Path) -> Path:
    with atomic_output(dst, "wb") as fh:
        fh.write(src.read_bytes())
    return dst


def write_site(records: Mapping[str, Mapping], out_dir, results_dir,
               figures: Mapping | None = None, curves_dir=None,
               traces: Mapping | None = None) -> list[Path]:
    """Write the static site into ``out_dir`` (every file atomically); returns the paths.

    Parameters
    ----------
    records : dict
        File name → validated result record.
    out_dir : str or Path
        The site folder (created).  Pictures named in ``figures`` and
        ``suite_profile.png`` are expected there already (``fblin_gym.viz`` draws them).
    results_dir : str or Path
        Folder of the record files: each is copied to ``out_dir/results/`` byte for byte.
    figures : dict, optional
        Record file name → figure kind → picture path relative to ``out_dir``.
    curves_dir : str or Path, optional
        Folder of the learning curves (``<task>.png`` and ``.csv``, e.g.
        ``leaderboards/curves``); the tasks' curves are copied to ``out_dir/curves/``.
    traces : dict, optional
        Record file name → its sine-test trace file (copied to
        ``out_dir/traces/<record stem>.sine.json`` and linked under the record).
    """
    out_dir, results_dir = Path(out_dir), Path(results_dir)
    written = [_copy(results_dir / f, out_dir / "results" / f) for f in sorted(records)]
    names = {f: trace_name(f) for f in sorted(traces or {})}
    for f, name in names.items():
        written.append(_copy(Path(traces[f]), out_dir / TRACES / name))
    if curves_dir is not None and Path(curves_dir).is_dir():
        stems = {Path(page_name(r["env_id"])).stem for r in records.values()}
        for stem in sorted(stems):
            for suffix in (".png", ".csv"):
                src = Path(curves_dir) / f"{stem}{suffix}"
                if src.is_file():
                    written.append(_copy(src, out_dir / CURVES_DIR / src.name))
    for name, text in site_pages(records, out_dir, figures, names).items():
        with atomic_output(out_dir / name, "w") as fh:
            fh.write(text)
        written.append(out_dir / name)
    assets = resources.files("fblin_gym") / "data" / "site"
    for a in ASSETS:
        with atomic_output(out_dir / a, "w") as fh:
            fh.write((assets / a).read_text(encoding="utf-8"))
        written.append(out_dir / a)
    return written
