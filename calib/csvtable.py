"""The CSV files fkcal reads (measurements, compensation targets, design pools): a header
row and data rows, with the leniency of files from other tools.

- A UTF-8 byte-order mark (a spreadsheet's) is dropped; CRLF line ends are read.
- Blank lines and comment lines (first non-blank character ``#``) are skipped, so a
  measuring device's preamble may stay in the file. Row numbers stay file lines.
- A header written as the last comment line before the data, as ``numpy.savetxt(...,
  header=...)`` does ("# q1,q2,..."), is taken when the first line after the comments
  holds only numbers.
- A missing column's message says when the file is not comma-separated or the column is
  there in another case.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass

from calib.errors import CalibError, DataError

OTHER_DELIMITERS = (";", "\t", "|")


@dataclass(frozen=True)
class CsvTable:
    """A CSV file's header and data rows.

    Attributes:
        header: Column names, stripped of blanks.
        rows: The data rows (blank and comment lines skipped), each as many fields as the header.
        lines: File line of each row (the first line is 1).
    """

    header: list[str]
    rows: list[list[str]]
    lines: list[int]

    def column(self) -> dict[str, int]:
        """Index of each column name (the last, if one appears twice)."""
        return {name: k for k, name in enumerate(self.header)}


def read_table(
    text: str,
    source: str,
    check_header: Callable[[list[str]], None],
    header_hint: str = "",
    error: type[CalibError] = DataError,
) -> CsvTable:
    """Header and data rows of CSV text.

    Args:
        text: The file's text.
        source: The file, for messages.
        check_header: Called with the header before any data row is read, so that a
            header's error is the one reported.
        header_hint: What the header holds, for the message on an empty file.
        error: The exception to raise.

    Returns:
        The table; ``rows`` may be empty.

    Raises:
        error: an empty file, or a row with another number of fields than the header;
            and what ``check_header`` raises.
    """
    reader = csv.reader(io.StringIO(text.removeprefix("\ufeff")))
    comment: list[str] | None = None
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    for row in reader:
        line = reader.line_num
        first = row[0].lstrip() if row else ""
        if first.startswith("#"):
            comment = [first[1:], *row[1:]]
            continue
        if not first and all(not c.strip() for c in row):  # a blank line (or a row of empty cells)
            continue
        if header is None:
            savetxt = comment is not None and _numbers(row) and not any(_numbers([c]) for c in comment if c.strip())
            header = [c.strip() for c in (comment if comment is not None and savetxt else row)]
            check_header(header)
            if not savetxt:
                continue
        if len(row) != len(header):
            raise error(f"{source}, row {line}: {len(row)} fields, header has {len(header)}")
        rows.append(row)
        lines.append(line)
    if header is None:
        raise error(f"{source}: empty file; expected a header row" + (f" {header_hint}" if header_hint else ""))
    return CsvTable(header, rows, lines)


def missing_column(header: list[str], name: str) -> str:
    """Why a column may be missing, as a parenthesis for the message (or "" when it is not)."""
    if name in header:
        return ""
    if len(header) == 1:
        for d in OTHER_DELIMITERS:
            if d in header[0]:
                return f" (the header is one field holding {d!r}: fkcal reads comma-separated values)"
    folded = {c.lower(): c for c in header}
    if name.lower() in folded:
        return f" (the header has '{folded[name.lower()]}': column names are case-sensitive)"
    return ""


def _numbers(row: list[str]) -> bool:
    """Every field a number."""
    try:
        for c in row:
            float(c)
    except ValueError:
        return False
    return True
