"""The CSV files fkcal reads (measurements, compensation targets, design pools): a header
row and data rows, with the leniency of files from other tools.

- A UTF-8 byte-order mark (a spreadsheet's) is dropped; CRLF line ends are read; blanks
  after a comma are skipped (``"q1", "q2"``); a spreadsheet's ``sep=,`` first line is read.
- Blank lines and comment lines (first non-blank character ``#``) are skipped, so a
  measuring device's preamble may stay in the file. After the header, a line starting with
  ``#`` that has as many fields as the header is a data row (a spreadsheet's ``#N/A``, a
  point ID ``#10``), refused by its value rather than dropped. Row numbers stay file lines.
- A quoted field left open, text after a quoted field's closing quote and a field over the
  csv module's size limit are bad input naming the row (Python's csv would read the rest of the
  file into an open quote).
- A header written as the last comment line before the data, as ``numpy.savetxt(...,
  header=...)`` does ("# q1,q2,..."), is taken when the first line after the comments
  holds only numbers.
- A missing column's message says when the file is not comma-separated or the column is
  there in another case.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from calib.errors import CalibError, DataError

OTHER_DELIMITERS = (";", "\t", "|", " ")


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
    reader = csv.reader(_lines(text.removeprefix("\ufeff")), skipinitialspace=True, strict=True)
    comment: list[str] | None = None
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    while True:
        start = reader.line_num + 1  # a quoted field may span lines: the row's first
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as err:
            raise error(f"{source}, row {start}: {_csv_problem(str(err))}") from None
        line = start
        first = row[0].lstrip() if row else ""
        if first.startswith("#") and (header is None or len(row) != len(header)):
            comment = [first[1:], *row[1:]]
            continue
        if not first and all(not c.strip() for c in row):  # a blank line (or a row of empty cells)
            continue
        if header is None and first.lower().startswith("sep=") and len(row) <= 2:  # a spreadsheet's separator line
            sep = first[4:] or ("," if len(row) == 2 else "")
            if sep == ",":
                continue
            raise error(f"{source}, row {line}: sep={sep} (a spreadsheet's separator line): fkcal reads "
                        "comma-separated values; save the file as CSV with commas")
        if header is None:
            savetxt = comment is not None and _numbers(row) and not any(_numbers([c]) for c in comment if c.strip())
            header = [c.strip() for c in (comment if comment is not None and savetxt else row)]
            check_header(header)
            if not savetxt:
                continue
        if len(row) != len(header):
            # Decimal commas split (nearly) every value in two.
            why = " (decimal commas? fkcal reads '.' as the decimal mark)" if len(row) >= 1.5 * len(header) else ""
            raise error(f"{source}, row {line}: {len(row)} fields, header has {len(header)}{why}")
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


def _lines(text: str) -> Iterator[str]:
    """The text's lines with their ``\\n``, one at a time: ``io.StringIO`` would hold a copy
    of four bytes a character (230 MB for 200,000 rows) while the rows are parsed."""
    start = 0
    while (end := text.find("\n", start)) >= 0:
        yield text[start : end + 1]
        start = end + 1
    if start < len(text):
        yield text[start:]


def _csv_problem(message: str) -> str:
    """The csv module's error, in the file's terms."""
    if message == "unexpected end of data":
        return 'a quoted field (") is not closed before the end of the file'
    if "expected after" in message:
        return f'{message}: a quote inside a quoted field must be doubled ("")'
    return message


def _numbers(row: list[str]) -> bool:
    """Every field a number."""
    try:
        for c in row:
            float(c)
    except ValueError:
        return False
    return True
