"""Report pages shared by every study: PNG figures, report.md, a self-contained report.html
and summary.json, each written atomically."""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from calib.io import atomic_write_bytes, atomic_write_text, json_text  # noqa: E402


def png_bytes(fig) -> bytes:
    """A matplotlib figure as PNG bytes (no timestamp: same figure, same bytes); closes it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def markdown_to_html(md_text: str, title: str) -> str:
    """A minimal Markdown-to-HTML for this report's own subset (headings, tables, lists, images)."""
    body, in_table = [], False
    for line in md_text.split("\n"):
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if all(set(c) <= set("-") and c for c in cells):
                continue
            if not in_table:
                body.append("<table>")
                in_table = True
                body.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
            else:
                body.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            body.append("</table>")
            in_table = False
        if line.startswith("!["):
            alt, src = line[2:].split("](")
            body.append(f'<p><img alt="{html.escape(alt)}" src="{src[:-1]}"></p>')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{html.escape(line[level:].strip())}</h{level}>")
        elif line.startswith("- "):
            body.append(f"<li>{html.escape(line[2:])}</li>")
        elif line.strip():
            text = html.escape(line).replace("**", "")
            body.append(f"<p>{text}</p>")
    if in_table:
        body.append("</table>")
    style = ("body{font-family:sans-serif;max-width:70em;margin:2em auto;}table{border-collapse:collapse;}"
             "td,th{border:1px solid #bbb;padding:2px 8px;text-align:right;}img{max-width:100%;}")
    return ("<!DOCTYPE html>\n<html><head><meta charset='utf-8'>" f"<title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_pages(
    out: str | Path, title: str, markdown: Callable[[dict[str, str]], str], pngs: dict[str, bytes], summary: dict
) -> Path:
    """Write ``figure_<key>.png``, ``report.md`` (figures by file), ``report.html`` (figures
    embedded) and ``summary.json`` into ``out``.

    Args:
        out: The report folder (created).
        title: HTML title.
        markdown: figure key -> image source, to the Markdown text.
        pngs: figure key -> PNG bytes.
        summary: The summary document (``"format": "fkcal.summary/1"`` is stamped).

    Returns:
        The path of report.html.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = {key: atomic_write_bytes(out / f"figure_{key}.png", data).name for key, data in pngs.items()}
    atomic_write_text(out / "report.md", markdown(names))
    embedded = {k: "data:image/png;base64," + base64.b64encode(v).decode() for k, v in pngs.items()}
    atomic_write_text(out / "report.html", markdown_to_html(markdown(embedded), title))
    doc = {k: v for k, v in summary.items() if k != "_kind"}
    atomic_write_text(out / "summary.json", json_text(summary.get("_kind", "summary"), doc, sort_keys=True))
    return out / "report.html"
