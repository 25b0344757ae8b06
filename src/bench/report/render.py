"""Report blocks rendered twice: Markdown (reads on GitHub) and one self-contained HTML file.

A block is a tuple: ("h1" | "h2" | "p", text), ("list", items), ("table", DataFrame),
("image", file name in the report's folder, alt text), ("details", summary, DataFrame). Text may
hold `code` and **bold**, the only Markdown this harness writes.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import pandas as pd


def to_markdown(blocks: list) -> str:
    parts = []
    for kind, *content in blocks:
        if kind in ("h1", "h2"):
            parts.append("#" * int(kind[1]) + " " + content[0])
        elif kind == "p":
            parts.append(content[0])
        elif kind == "list":
            parts.append("\n".join(f"- {item}" for item in content[0]))
        elif kind == "table":
            parts.append(markdown_table(content[0]))
        elif kind == "image":
            parts.append(f"![{content[1]}]({content[0]})")
        elif kind == "details":
            parts.append(f"<details><summary>{content[0]}</summary>\n\n{markdown_table(content[1])}\n\n</details>")
    return "\n\n".join(parts) + "\n"


def markdown_table(frame: pd.DataFrame) -> str:
    """pandas' to_markdown (tabulate's pipe table), every cell as the text it already is."""
    cells = frame.astype(str).map(lambda text: text.replace("|", "\\|"))
    return cells.to_markdown(index=False, disable_numparse=True)


def inline(text: str) -> str:
    """The Markdown this module writes inside text (`code`, **bold**) as HTML."""
    text = html.escape(str(text))
    text = re.sub(r"`([^`]+)`", r"<code>\1</code>", text)
    return re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", text)


def html_table(frame: pd.DataFrame) -> str:
    """pandas' to_html of the cells and headers already turned into HTML (inline)."""
    cells = frame.astype(str).map(inline).rename(columns=inline)
    return cells.to_html(index=False, escape=False, border=0)


STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;font-size:0.9em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
    "th{background:#f3f3f3}code{background:#f3f3f3;padding:0 3px}img{max-width:100%}"
)


def to_html(blocks: list, folder: Path, title: str) -> str:
    parts = []
    for kind, *content in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{inline(content[0])}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{inline(content[0])}</p>")
        elif kind == "list":
            parts.append("<ul>" + "".join(f"<li>{inline(item)}</li>" for item in content[0]) + "</ul>")
        elif kind == "table":
            parts.append(html_table(content[0]))
        elif kind == "image":
            data = base64.b64encode((folder / content[0]).read_bytes()).decode()
            parts.append(f'<img src="data:image/png;base64,{data}" alt="{html.escape(content[1])}">')
        elif kind == "details":
            parts.append(f"<details><summary>{inline(content[0])}</summary>{html_table(content[1])}</details>")
    body = "\n".join(parts)
    return f'<!doctype html>\n<html><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{STYLE}</style></head>\n<body>\n{body}\n</body></html>\n'
