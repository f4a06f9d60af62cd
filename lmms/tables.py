"""Typed CSV tables (``summary.csv``, ``scale.csv``): rows of dicts written exactly and read
back with the same types.

Floats are written as their shortest exact repr (so reading gives back the same numbers),
integers as integers, strings as they are, ``None`` as an empty cell.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any


def format_rows(rows: Sequence[dict[str, Any]], columns: Sequence[str],
                int_columns: Collection[str], str_columns: Collection[str] = ()) -> str:
    """CSV text with header ``columns`` and one line per row (missing keys: empty cells)."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(columns)
    for row in rows:
        out = []
        for c in columns:
            v = row.get(c)
            if v is None:
                out.append("")
            elif c in str_columns:
                out.append(str(v))
            elif c in int_columns:
                out.append(str(int(v)))
            else:
                out.append(repr(float(v)))
        wr.writerow(out)
    return buf.getvalue()


def parse_rows(path: str | os.PathLike[str], expected: Callable[[tuple[str, ...]], Sequence[str]],
               int_columns: Collection[str], str_columns: Collection[str] = ()
               ) -> list[dict[str, Any]]:
    """Rows of a table written by :func:`format_rows`. ``expected(header)`` gives the header
    the file must have (it may depend on the header, e.g. on a number of phases); a mismatch
    raises ``ValueError`` naming the file."""
    p = Path(path)
    with p.open(newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        header = tuple(next(rd, ()))
        want = tuple(expected(header))
        if header != want:
            raise ValueError(f"{p}: header is {','.join(header)!r}, expected "
                             f"{','.join(want)!r}")
        rows = []
        for line in rd:
            row: dict[str, Any] = {}
            for c, v in zip(header, line, strict=True):
                if c in str_columns:
                    row[c] = v
                else:
                    row[c] = None if v == "" else (int(v) if c in int_columns else float(v))
            rows.append(row)
    return rows
