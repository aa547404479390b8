"""The ULog writer's encoding, property-tested against pyulog (the PX4 project's reference parser)."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyulog import ULog

from sitl_peg.recorder.export.ulog import (
    DEBUG,
    EMERG,
    INT_RANGES,
    MAGIC,
    ULogError,
    ULogField,
    ULogWriter,
)

SCALAR_TYPES = ["int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t", "int64_t", "uint64_t",
                "float", "double", "bool"]
NUMPY = {"int8_t": np.int8, "uint8_t": np.uint8, "int16_t": np.int16, "uint16_t": np.uint16, "int32_t": np.int32,
         "uint32_t": np.uint32, "int64_t": np.int64, "uint64_t": np.uint64, "float": np.float32,
         "double": np.float64}


def _value(t: str) -> st.SearchStrategy:
    if t in INT_RANGES:
        lo, hi = INT_RANGES[t]
        return st.integers(lo, hi)
    if t == "float":
        return st.floats(width=32)
    if t == "double":
        return st.floats()
    return st.booleans()


@st.composite
def _formats(draw: st.DrawFn) -> list[tuple[str, list[ULogField], list[list[object]]]]:
    """1-3 formats, each a uint64 timestamp plus 1-6 scalar, array or char fields, with 1-4 samples."""
    out = []
    for i in range(draw(st.integers(1, 3))):
        fields = [ULogField("uint64_t", "timestamp")]
        for j in range(draw(st.integers(1, 6))):
            t = draw(st.sampled_from([*SCALAR_TYPES, "char"]))
            n = draw(st.integers(1, 5)) if t == "char" else draw(st.sampled_from([0, 0, 1, 3]))
            fields.append(ULogField(t, f"f{j}", n))
        stamps = sorted(draw(st.lists(st.integers(0, 2**63), min_size=1, max_size=4)))
        rows = []
        for ts in stamps:
            row: list[object] = [ts]
            for f in fields[1:]:
                if f.type == "char":
                    row.append(draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=f.length)))
                elif f.length:
                    row.append(draw(st.lists(_value(f.type), min_size=f.length, max_size=f.length)))
                else:
                    row.append(draw(_value(f.type)))
            rows.append(row)
        out.append((f"topic_{i}", fields, rows))
    return out


def _same(got: np.ndarray, want: list[object], t: str) -> None:
    if t == "bool":
        assert got.tolist() == [int(v) for v in want]
    elif t in ("float", "double"):
        np.testing.assert_array_equal(got, np.array(want, dtype=NUMPY[t]))  # exact; NaN == NaN here
    else:
        assert got.tolist() == want


@settings(max_examples=60, deadline=None)
@given(formats=_formats(), start=st.integers(0, 2**64 - 1))
def test_data_round_trips_through_pyulog(formats, start: int) -> None:
    buf = io.BytesIO()
    w = ULogWriter(buf, start)
    for name, fields, _ in formats:
        w.add_format(name, fields)
    ids = {name: w.add_logged(name) for name, _, _ in formats}
    for name, _, rows in formats:
        for row in rows:
            w.data(ids[name], row)
    buf.seek(0)
    u = ULog(buf)
    assert not u.file_corruption and u.start_timestamp == start
    for name, fields, rows in formats:
        d = u.get_dataset(name)
        types = {f.field_name: f.type_str for f in d.field_data}
        for k, f in enumerate(fields):
            if f.type == "char":  # pyulog gives a char[n] as n int8 columns
                raw = [v.encode().ljust(f.length, b"\0") for v in (r[k] for r in rows)]
                for c in range(f.length):
                    assert d.data[f"{f.name}[{c}]"].tolist() == [b[c] for b in raw]
            elif f.length:
                for c in range(f.length):
                    assert types[f"{f.name}[{c}]"] == f.type
                    _same(d.data[f"{f.name}[{c}]"], [r[k][c] for r in rows], f.type)
            else:
                assert types[f.name] == f.type
                _same(d.data[f.name], [r[k] for r in rows], f.type)


_KEY = st.from_regex(r"[a-z][a-z0-9_]{0,30}", fullmatch=True)
_PARAM = st.from_regex(r"[A-Z][A-Z0-9_]{0,15}", fullmatch=True)
_TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"), max_size=300)


@settings(max_examples=60, deadline=None)
@given(
    info=st.dictionaries(_KEY, _TEXT, max_size=5),
    params=st.dictionaries(
        _PARAM, st.one_of(st.integers(-(2**31), 2**31 - 1), st.floats(width=32, allow_nan=False)), max_size=5
    ),
    logs=st.lists(st.tuples(st.integers(EMERG, DEBUG), st.integers(0, 2**40), _TEXT), max_size=5),
    multi=_TEXT,
)
def test_info_parameters_and_logging_round_trip(info, params, logs, multi) -> None:
    buf = io.BytesIO()
    w = ULogWriter(buf, 0)
    w.add_format("t", [ULogField("uint64_t", "timestamp")])
    for k, v in info.items():
        w.info(k, v)
    for k, v in params.items():
        w.parameter(k, v)
    w.info_multiple("notes", multi)
    w.add_logged("t")
    for level, ts, text in sorted(logs, key=lambda x: x[1]):
        w.logging(level, ts, text)
    buf.seek(0)
    u = ULog(buf)
    assert {k: u.msg_info_dict[k] for k in info} == info
    assert u.initial_parameters == params
    assert all(type(u.initial_parameters[k]) is type(v) for k, v in params.items())  # int32_t vs float
    assert u.msg_info_multiple_dict["notes"] == [[multi]]
    got = [(m.log_level, m.timestamp, m.message) for m in u.logged_messages]
    assert got == sorted(logs, key=lambda x: x[1])


def test_header_and_flag_bits_are_the_spec_bytes() -> None:
    buf = io.BytesIO()
    ULogWriter(buf, 1234)
    raw = buf.getvalue()
    assert raw[:7] == MAGIC == bytes([0x55, 0x4C, 0x6F, 0x67, 0x01, 0x12, 0x35]) and raw[7] == 1
    assert struct.unpack("<Q", raw[8:16]) == (1234,)
    size, kind = struct.unpack("<HB", raw[16:19])
    assert (size, chr(kind)) == (40, "B") and raw[19:59] == bytes(40)  # no flags, no appended data


def test_a_long_text_is_split_into_continued_info_multiple_messages() -> None:
    buf = io.BytesIO()
    w = ULogWriter(buf, 0)
    text = "x" * 150_000
    w.info_multiple("big", text)
    buf.seek(0)
    assert "".join(ULog(buf).msg_info_multiple_dict["big"][0]) == text


def test_what_the_format_cannot_hold_is_refused() -> None:
    w = ULogWriter(io.BytesIO(), 0)
    with pytest.raises(ULogError, match="unknown ULog type"):
        ULogField("float32", "x")
    with pytest.raises(ULogError, match="a char field needs a length"):
        ULogField("char", "name")
    w.add_format("a", [ULogField("uint64_t", "timestamp"), ULogField("uint8_t", "n")])
    w.add_format("no_ts", [ULogField("float", "x")])
    w.add_format("ts_second", [ULogField("float", "x"), ULogField("uint64_t", "timestamp")])
    for name in ("no_ts", "ts_second"):
        with pytest.raises(ULogError, match="does not start with a 'uint64_t timestamp'"):
            w.add_logged(name)
    with pytest.raises(ULogError, match="already defined"):
        w.add_format("a", [ULogField("uint64_t", "timestamp")])
    a = w.add_logged("a")
    with pytest.raises(ULogError, match="definitions section, which has ended"):
        w.add_format("b", [ULogField("uint64_t", "timestamp")])
    w.data(a, [10, 1])
    with pytest.raises(ULogError, match="before the previous sample"):
        w.data(a, [9, 1])
    with pytest.raises(ULogError, match="argument out of range|format requires"):
        w.data(a, [11, 256])
    with pytest.raises(ULogError, match="which add_logged never returned"):
        w.data(7, [11, 1])
    with pytest.raises(ULogError, match="outside int32_t"):
        w.parameter("BIG", 2**31)
    with pytest.raises(ULogError, match="at most once"):
        w.info("k", "v")
        w.info("k", "w")
    with pytest.raises(ULogError, match="ASCII digits"):
        w.logging(6, 0, "level 6 is not the digit '6'")
    with pytest.raises(ULogError, match="overflows a float"):
        w.info("f", 1e39, "float")
