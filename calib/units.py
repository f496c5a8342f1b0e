"""Display units of reports and tables: the thesis' mm, deg, 1e-3 deg/(N m), um.

Values inside the library and in files are SI; only what people read is converted.
"""

from __future__ import annotations

import numpy as np

# Parameter kind -> (factor from SI, unit label).
DISPLAY = {
    "length": (1e3, "mm"),
    "ct_length": (1.0, "m"),
    "angle": (np.rad2deg(1.0), "deg"),
    "ct_angle": (np.rad2deg(1.0), "deg"),
    "compliance": (np.rad2deg(1.0) * 1e3, "1e-3 deg/N m"),
}


def to_display(kind: str, value: float) -> float:
    """An SI parameter value in the thesis' unit for its kind."""
    return value * DISPLAY[kind][0]


def unit_of(kind: str) -> str:
    return DISPLAY[kind][1]


def format_table(header: list[str], rows: list[list[str]]) -> str:
    """A plain-text table with right-aligned columns."""
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    line = lambda cells: "  ".join(str(c).rjust(w) for c, w in zip(cells, widths, strict=True))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])
