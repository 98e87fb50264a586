"""Bench records (fcsjax.files.records): a UTF-8 byte order mark (Excel writes one) before the header is
read past, and the same file with and without it reads identically."""

import numpy as np
import pytest

from fcsjax.files import records

BOM = b"\xef\xbb\xbf"


def _record(tmp_path):
    ts = np.linspace(0.0, 0.1, 11)
    outputs = {"theta_s": 0.01 * np.sin(ts), "current_1": 1e-3 * np.cos(ts), "p_a_1": 1e6 + 1e5 * ts}
    path = tmp_path / "plain.csv"
    records.write_csv(path, ts, outputs)
    return path


def test_a_byte_order_mark_reads_like_the_same_file_without_it(tmp_path):
    plain = _record(tmp_path)
    marked = tmp_path / "excel.csv"
    marked.write_bytes(BOM + plain.read_bytes())
    assert marked.read_bytes()[:3] == BOM and plain.read_bytes()[:4] == b"time"
    ts0, out0 = records.read_csv(plain)
    ts1, out1 = records.read_csv(marked)
    np.testing.assert_array_equal(ts1, ts0)
    assert list(out1) == list(out0) == ["theta_s", "current_1", "p_a_1"]
    for name in out0:
        np.testing.assert_array_equal(out1[name], out0[name])


def test_header_cell_ignores_a_leading_byte_order_mark():
    """For a reader that opens the file without utf-8-sig and parses the header line itself."""
    assert records.header_cell("\ufefftime [s]") == records.header_cell("time [s]") == ("time", "s")
    assert records.header_cell("x\ufeff [s]") is None  # only a leading mark is read past


def test_a_mark_only_at_the_start_and_a_non_utf8_file_are_one_line_errors(tmp_path):
    plain = _record(tmp_path)
    lines = plain.read_bytes().split(b"\n")
    inner = tmp_path / "inner.csv"
    inner.write_bytes(lines[0] + b"\n" + BOM + b"\n".join(lines[1:]))  # a mark inside the data is no number
    with pytest.raises(records.CsvError, match=r"inner.csv:2: column 'time'"):
        records.read_csv(inner)
    latin = tmp_path / "latin.csv"
    latin.write_bytes(b"time [s],theta_s [\xb0]\n0,1\n")
    with pytest.raises(records.CsvError, match=r"latin.csv: not a UTF-8 text CSV file") as e:
        records.read_csv(latin)
    assert "\n" not in str(e.value)
