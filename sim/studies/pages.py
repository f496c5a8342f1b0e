"""Report pages shared by every study: PNG figures, report.md, a self-contained report.html
and summary.json, each written atomically."""

from __future__ import annotations

import base64
import html
import io
import re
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


def _inline(text: str) -> str:
    """Escape one line of text, then render the inline Markdown this project writes:
    ``**strong**`` and ```code```."""
    out = html.escape(text, quote=False)
    out = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", out)


def markdown_to_html(md_text: str, title: str) -> str:
    """HTML5 for the Markdown subset the reports write: headings, paragraphs, ``- `` lists,
    pipe tables (first row the header), ``![alt](src)`` images on their own line, and
    ``**strong**`` / ```code``` inline. Written directly (no Markdown dependency) so that
    every element is closed and nested as HTML requires (tests/test_report_polish.py
    checks it)."""
    body: list[str] = []
    block = None  # "table" or "ul" while one is open

    def close_block():
        nonlocal block
        if block == "table":
            body.append("</tbody></table>")
        elif block == "ul":
            body.append("</ul>")
        block = None

    for line in md_text.split("\n"):
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if all(c and set(c) <= set("-:") for c in cells):
                continue  # the header separator
            if block != "table":
                close_block()
                body.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in cells)
                            + "</tr></thead><tbody>")
                block = "table"
            else:
                body.append("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in cells) + "</tr>")
            continue
        if line.startswith("- "):
            if block != "ul":
                close_block()
                body.append("<ul>")
                block = "ul"
            body.append(f"<li>{_inline(line[2:])}</li>")
            continue
        close_block()
        image = re.fullmatch(r"!\[([^\]]*)\]\(([^)]+)\)", line.strip())
        if image:
            alt, src = image.groups()
            body.append(f'<figure><img alt="{html.escape(alt)}" src="{html.escape(src)}"></figure>')
        elif line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")), 6)
            body.append(f"<h{level}>{_inline(line[level:].strip())}</h{level}>")
        elif line.strip():
            body.append(f"<p>{_inline(line)}</p>")
    close_block()
    style = ("body{font-family:sans-serif;max-width:70em;margin:2em auto;}table{border-collapse:collapse;}"
             "td,th{border:1px solid #bbb;padding:2px 8px;text-align:right;}img{max-width:100%;}"
             "figure{margin:1em 0;}")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{style}</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")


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
