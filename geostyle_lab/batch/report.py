"""The batch's summary table: ``summary.csv``, ``summary.md``, ``summary.html`` and the dry-run list."""

from __future__ import annotations

import csv
import html
import io
from pathlib import Path

from geostyle_lab.batch.manifest import Manifest, format_value
from geostyle_lab.errors import ConfigError
from geostyle_lab.metrics import SUMMARY_KEYS

__all__ = ["METRIC_COLUMNS", "SUMMARY_COLUMNS", "check_sort", "dry_run_table", "sort_rows", "write_summary"]

#: Metrics of each job shown in the summary table (from the job's metrics.json).
METRIC_COLUMNS = SUMMARY_KEYS
#: Columns of summary.csv / summary.md / summary.html, in order.
SUMMARY_COLUMNS = (
    "id",
    "name",
    "mesh",
    "style",
    "overrides",
    "status",
    "error",
    "seconds",
    *METRIC_COLUMNS,
    "thumbnail",
)
#: The column sorting of summary.html (click a header).
SORT_JS = Path(__file__).resolve().parent.parent / "data" / "summary_sort.js"


def check_sort(key: str) -> str:
    """The column named by a ``--sort`` key (``-`` prefix: descending), or a ConfigError."""
    name = key[1:] if key.startswith("-") else key
    if name not in SUMMARY_COLUMNS:
        raise ConfigError(
            f"--sort {key!r}: expected one of {', '.join(SUMMARY_COLUMNS)} (prefix - for descending)"
        )
    return name


def sort_rows(rows: list[dict], key: str | None) -> list[dict]:
    """Rows sorted by column ``key`` (``-key``: descending); empty values last, order kept on ties."""
    if not key:
        return list(rows)
    name = check_sort(key)
    descending = key.startswith("-")
    present = [r for r in rows if r.get(name) not in (None, "")]
    empty = [r for r in rows if r.get(name) in (None, "")]

    def value(r):
        v = r[name]
        return (0, float(v), "") if isinstance(v, int | float) else (1, 0.0, str(v))

    return sorted(present, key=value, reverse=descending) + empty


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_summary(rows: list[dict], out_dir: str | Path, *, sort: str | None = None) -> dict[str, Path]:
    """``summary.csv`` and ``summary.md`` (in ``sort`` order) and ``summary.html`` (sortable)."""
    out = Path(out_dir)
    rows = sort_rows(rows, sort)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _fmt(r.get(k)) for k in SUMMARY_COLUMNS})
    paths = {"csv": out / "summary.csv", "md": out / "summary.md", "html": out / "summary.html"}
    paths["csv"].write_text(buf.getvalue())
    paths["md"].write_text(_markdown(rows))
    paths["html"].write_text(_html(rows))
    return paths


def _markdown(rows: list[dict]) -> str:
    cols = [c for c in SUMMARY_COLUMNS if c != "thumbnail"]
    done = sum(r["status"] == "done" for r in rows)
    lines = [
        "# geostyle batch summary",
        "",
        f"{len(rows)} jobs: {done} done, {len(rows) - done} failed or pending.",
        "",
        "| before / after | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for r in rows:
        thumb = f"![{r['id']}]({r['thumbnail']})" if r.get("thumbnail") else ""
        cells = [_fmt(r.get(c)).replace("|", "\\|") for c in cols]
        lines.append(f"| {thumb} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _html(rows: list[dict]) -> str:
    cols = [c for c in SUMMARY_COLUMNS if c != "thumbnail"]
    head = "<th>before / after</th>" + "".join(
        f"<th title='click to sort'>{html.escape(c)}</th>" for c in cols
    )
    body = []
    for r in rows:
        if r.get("thumbnail"):
            src = html.escape(r["thumbnail"], quote=True)
            thumb = f"<a href='{src}'><img src='{src}' alt='{html.escape(r['id'])}' width='320'></a>"
        else:
            thumb = ""
        cells = []
        for c in cols:
            v = r.get(c)
            data = "" if v is None else (str(int(v)) if isinstance(v, bool) else str(v))
            cls = f" class='{html.escape(str(v))}'" if c == "status" else ""
            cells.append(f"<td data-v='{html.escape(data, quote=True)}'{cls}>{html.escape(_fmt(v))}</td>")
        body.append(f"<tr><td data-v=''>{thumb}</td>" + "".join(cells) + "</tr>")
    return (
        "<!doctype html>\n<html><head><meta charset='utf-8'><title>geostyle batch summary</title>\n<style>"
        "body{font-family:sans-serif;margin:1em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px}th{cursor:pointer;background:#eee}"
        "th[data-dir=asc]::after{content:' \\25B2'}th[data-dir=desc]::after{content:' \\25BC'}"
        "td.failed{color:#b00;font-weight:bold}td.pending{color:#a60}</style></head><body>\n"
        f"<h1>geostyle batch summary</h1><p>{len(rows)} jobs; click a column header to sort.</p>\n"
        f"<table><thead><tr>{head}</tr></thead><tbody>\n" + "\n".join(body) + "\n</tbody></table>\n"
        "<script>\n" + SORT_JS.read_text(encoding="utf-8") + "</script></body></html>\n"
    )


def dry_run_table(manifest: Manifest) -> str:
    """The expanded job list as printed by ``geostyle batch --dry-run``."""
    lines = [f"{len(manifest.jobs)} jobs from {manifest.path} (base preset: {manifest.preset or 'paper'})"]
    common = manifest.jobs[0].base_overrides if manifest.jobs else {}
    if common and all(j.base_overrides == common for j in manifest.jobs):
        lines.append("  base overrides: " + " ".join(f"{k}={format_value(v)}" for k, v in common.items()))
    width = max(len(j.id) for j in manifest.jobs)
    for j in manifest.jobs:
        over = " ".join(f"{k}={format_value(v)}" for k, v in j.overrides.items()) or "-"
        style = j.style or (f"lora:{j.lora}" if j.lora else "-")
        lines.append(f"  {j.id:<{width}}  mesh={j.mesh}  style={style}  {over}")
    return "\n".join(lines)
