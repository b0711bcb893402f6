"""Fast, strict reading of raw delimited files into numpy columns (shared by the readers).

Columns are selected by name (extra ones are ignored). Anything malformed becomes a
:class:`DataFormatError` naming the file, the column and the row. Rows are reported as the
**1-based data row** (the header is not counted; in a file with a header, line = row + 1).
The fast path is pyarrow's multithreaded CSV parser; when it rejects a file, a slow scan of
the text (error path only) finds the first offending row so the message can name it.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from dlirl.errors import DataFormatError

NULLS = ["", "NaN", "nan", "NA", "N/A", "null", "NULL"]


def header_of(path: Path, delimiter: str = ",") -> list[str]:
    """The column names on the first line of ``path``; errors for a missing or empty file."""
    if not path.is_file():
        raise DataFormatError("missing file", file=path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:  # tolerate a BOM
            first = fh.readline()
    except UnicodeDecodeError:
        raise DataFormatError("not a UTF-8 text file", file=path) from None
    if not first.strip():
        raise DataFormatError("empty file (no header line)", file=path)
    names = [c.strip().strip('"') for c in first.rstrip("\r\n").split(delimiter)]
    for name in names:
        # a NUL or other control byte makes a name silently miss its column (optional ones
        # would just be dropped)
        if any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
            raise DataFormatError("column name in the header line contains a control character "
                                  "(NUL byte or similar)", file=path, column=name)
    return names


def _scan_for_error(path: Path, names: list[str], numeric: set[str], delimiter: str | None,
                    header: bool) -> DataFormatError:
    """Slow scan (error path only): the first row with a wrong field count or a bad number."""
    idx = {n: i for i, n in enumerate(names)}
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return DataFormatError("not a UTF-8 text file", file=path)
    lines = text.splitlines()
    start = 1 if header else 0
    reader = csv.reader(io.StringIO("\n".join(lines[start:])), delimiter=delimiter) if delimiter \
        else (ln.split() for ln in lines[start:])
    for row_no, fields in enumerate(reader, start=1):
        if not fields or all(not f.strip() for f in fields):
            continue
        if len(fields) != len(names):
            return DataFormatError(
                f"expected {len(names)} fields, got {len(fields)} (truncated or malformed line)",
                file=path, row=row_no)
        for col in numeric:
            value = fields[idx[col]].strip()
            if value in NULLS:
                continue
            try:
                float(value)
            except ValueError:
                return DataFormatError(f"not a number: {value[:40]!r}", file=path, column=col,
                                       row=row_no)
    return DataFormatError("unreadable delimited file", file=path)


def _check_finite(path: Path, name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0]) + 1
        raise DataFormatError("missing, NaN or infinite value", file=path, column=name, row=row)


def read_columns(
    path: Path,
    *,
    numeric: Sequence[str],
    strings: Sequence[str] = (),
    optional_numeric: Sequence[str] = (),
    optional_strings: Sequence[str] = (),
    allow_missing: Sequence[str] = (),
    integers: Sequence[str] = (),
    delimiter: str = ",",
) -> dict[str, np.ndarray]:
    """Read the named columns of a delimited file with a header line.

    Numeric columns come back as float64 and must be finite (except those in
    ``allow_missing``, where a missing value is NaN); string columns as object arrays.
    Optional columns are returned only when present. Raises DataFormatError.
    The numeric columns in ``integers`` (ids, frames) come back as int64 where every value
    of the file's is a plain integer (parsed as such: no float round trip), else as float64
    like the others, for ``check_integer`` to name the first value that is not one.
    """
    table, num, txt = _parse(path, numeric=numeric, strings=strings,
                             optional_numeric=optional_numeric,
                             optional_strings=optional_strings, integers=integers,
                             delimiter=delimiter)
    out: dict[str, np.ndarray] = {}
    for col in num:
        out[col] = _joined(_checked_chunks(path, col, table.column(col), col not in allow_missing))
    for col in txt:
        column = table.column(col)
        if col in strings and column.null_count:
            nulls = column.is_null().to_numpy(zero_copy_only=False)
            raise DataFormatError("missing value", file=path, column=col,
                                  row=int(np.flatnonzero(nulls)[0]) + 1)
        out[col] = np.array(column.to_pylist(), dtype=object)  # no pandas (see _chunks)
    return out


def read_column_chunks(path: Path, *, numeric: Sequence[str],
                       optional_numeric: Sequence[str] = (), integers: Sequence[str] = (),
                       delimiter: str = ",") -> dict[str, list[np.ndarray]]:
    """``read_columns`` of numeric columns, each as the list of the parser's chunks (numpy
    views of its buffers, in file order, each checked finite): for a reader that puts the
    rows in its own order with one copy (``gather``) instead of two."""
    table, num, _ = _parse(path, numeric=numeric, optional_numeric=optional_numeric,
                           integers=integers, delimiter=delimiter)
    return {col: _checked_chunks(path, col, table.column(col), True) for col in num}


def gather(chunks: Sequence[np.ndarray], dest: np.ndarray | None = None) -> np.ndarray:
    """The rows of ``chunks`` (one column, in file order) as one array, with one copy: in
    file order, or row i of the file at ``dest[i]`` (a permutation)."""
    if dest is None or len(chunks) == 0:
        return _joined(chunks)
    out = np.empty(len(dest), dtype=chunks[0].dtype)
    at = 0
    for c in chunks:
        out[dest[at:at + len(c)]] = c
        at += len(c)
    return out


def in_chunks(path: Path, name: str, chunks: list[np.ndarray],
              check: Callable[[Path, str, np.ndarray], np.ndarray]) -> list[np.ndarray]:
    """``check(path, name, chunk)`` of every chunk of a column; where one fails, the error
    of the whole column (its row counted from the file's start)."""
    try:
        return [check(path, name, c) for c in chunks]
    except DataFormatError:
        check(path, name, _joined(chunks))
        raise


def _joined(chunks: Sequence[np.ndarray]) -> np.ndarray:
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _parse(path: Path, *, numeric: Sequence[str], strings: Sequence[str] = (),
           optional_numeric: Sequence[str] = (), optional_strings: Sequence[str] = (),
           integers: Sequence[str] = (), delimiter: str = ","
           ) -> tuple[pa.Table, list[str], list[str]]:
    """The Arrow table of the named columns (see ``read_columns``) and the numeric and
    string columns present; DataFormatError for a missing column, a file pyarrow refuses
    (the first bad row found by a slow scan) or one without data rows."""
    names = header_of(path, delimiter)
    present = set(names)
    for col in (*numeric, *strings):
        if col not in present:
            raise DataFormatError("missing column", file=path, column=col)
    num = [c for c in (*numeric, *optional_numeric) if c in present]
    txt = [c for c in (*strings, *optional_strings) if c in present]
    types: dict[str, pa.DataType] = {c: pa.float64() for c in num}
    types.update({c: pa.string() for c in txt})

    def read(int_cols: Sequence[str]) -> pa.Table:
        return pacsv.read_csv(
            path,
            parse_options=pacsv.ParseOptions(delimiter=delimiter),
            convert_options=pacsv.ConvertOptions(
                include_columns=num + txt, column_types={**types, **dict.fromkeys(
                    int_cols, pa.int64())}, null_values=NULLS, strings_can_be_null=True),
        )

    ints = [c for c in integers if c in num]
    try:
        try:
            table = read(ints)
        except pa.ArrowInvalid:  # e.g. 1.0 or 1e3 in an integer column: read it as floats
            if not ints:
                raise
            table = read([])
    except (pa.ArrowException, UnicodeDecodeError, ValueError):
        raise _scan_for_error(path, names, set(num), delimiter, header=True) from None
    if table.num_rows == 0:
        raise DataFormatError("no data rows (header only)", file=path)
    return table, num, txt


def _checked_chunks(path: Path, name: str, column: pa.ChunkedArray,
                    finite: bool) -> list[np.ndarray]:
    """A parsed numeric column as its chunks (``_chunks``), float ones checked finite where
    ``finite`` (errors name the file's row)."""
    chunks = _chunks(column)
    if finite and chunks[0].dtype.kind == "f":
        in_chunks(path, name, chunks, _finite)
    return chunks


def _finite(path: Path, name: str, values: np.ndarray) -> np.ndarray:
    _check_finite(path, name, values)
    return values


def _chunks(column: pa.ChunkedArray) -> list[np.ndarray]:
    """A parsed int64 or float64 column as numpy views of its chunks' buffers (no copy;
    pyarrow's ``to_numpy`` would import pandas: `dlirl ingest` of highD never loads it);
    a chunk with a missing value as float64 with NaN."""
    out = []
    for arr in column.chunks or [column.combine_chunks()]:
        if arr.null_count:
            arr = pc.fill_null(arr.cast(pa.float64()), float("nan"))
        dtype = np.dtype(np.int64 if pa.types.is_int64(arr.type) else np.float64)
        out.append(np.zeros(0, dtype=dtype) if len(arr) == 0 else np.frombuffer(
            arr.buffers()[1], dtype=dtype, count=len(arr), offset=arr.offset * dtype.itemsize))
    if len({c.dtype for c in out}) > 1:  # int chunks and float chunks (with a missing id)
        out = [c.astype(np.float64) for c in out]
    return out


def read_whitespace(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Read a headerless whitespace-separated numeric file with the given column names."""
    import pandas as pd

    if not path.is_file():
        raise DataFormatError("missing file", file=path)
    try:
        df = pd.read_csv(path, sep=r"\s+", header=None, names=list(names), dtype=np.float64,
                         engine="c", na_values=NULLS, keep_default_na=False)
    except pd.errors.EmptyDataError:
        raise DataFormatError("empty file", file=path) from None
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError):
        raise _scan_for_error(path, list(names), set(names), None, header=False) from None
    if len(df) == 0:
        raise DataFormatError("empty file", file=path)
    if df.iloc[:, -1].isna().any():  # a short (truncated) line leaves the last fields empty
        row = int(np.flatnonzero(df.iloc[:, -1].isna().to_numpy())[0]) + 1
        raise DataFormatError(f"expected {len(names)} fields (truncated or malformed line)",
                              file=path, row=row)
    out = {c: df[c].to_numpy(dtype=np.float64) for c in names}
    for c in names:
        _check_finite(path, c, out[c])
    return out


def check_integer(path: Path, name: str, values: np.ndarray) -> np.ndarray:
    """Values that must be whole numbers (ids, frames) as int64; errors name the first bad row."""
    if values.dtype.kind in "iu":  # parsed as integers (read_columns' ``integers``)
        if values.size and max(int(values.max()), -int(values.min())) > 2**62:
            row = int(np.argmax(np.abs(values.astype(np.float64)))) + 1
            raise DataFormatError("value out of range", file=path, column=name, row=row)
        return values.astype(np.int64, copy=False)
    bad = values != np.round(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0]) + 1
        raise DataFormatError(f"not a whole number: {float(values[row - 1]):g}", file=path, column=name,
                              row=row)
    if values.size and np.abs(values).max() > 2**62:
        row = int(np.argmax(np.abs(values))) + 1
        raise DataFormatError("value out of range", file=path, column=name, row=row)
    return values.astype(np.int64)


def check_track_order(path: Path, ids: np.ndarray, frames: np.ndarray, *, id_col: str,
                      frame_col: str) -> np.ndarray:
    """Stable order sorting rows by (id, frame); errors on a duplicate (id, frame) or on frames
    that go backwards within a vehicle's rows as they appear in the file."""
    if ids.size < 2 or bool(np.all(ids[1:] >= ids[:-1])):  # the usual case: already grouped
        order = np.arange(ids.size)
        sid, sfr = ids, frames
    else:
        order = np.argsort(ids, kind="stable")
        sid, sfr = ids[order], frames[order]
    same = sid[1:] == sid[:-1]
    step = np.diff(sfr)
    dup = same & (step == 0)
    back = same & (step < 0)
    for mask, what in ((dup, f"duplicate ({id_col}, {frame_col})"),
                       (back, f"{frame_col} goes backwards within a vehicle")):
        if mask.any():
            row = int(order[np.flatnonzero(mask)[0] + 1]) + 1
            raise DataFormatError(f"{what}: {id_col}={sid[np.flatnonzero(mask)[0] + 1]}",
                                  file=path, column=frame_col, row=row)
    return order
