"""Malformed records and model files, as careless tools and hostile users make them.

A seeded generator of the families of ``issue 16``: numbers a CSV user does not mean (``1_000``,
non-ASCII digits, ``0x10``, ``1e400``), ragged rows, repeated names, cut-off lines, binary bytes,
other encodings, huge cells and headers, timestamps gone wrong, gaps and jitter; and model files
with strings, booleans, NaN, deep nesting, huge integers, duplicate keys, absurd delays and
shapes. Each draw is ``(content, family)``; whatever erakit does with it must be a result or its
own error (``benchmarks/hardening.py`` counts, ``tests/test_hardening.py`` asserts).
"""

from __future__ import annotations

import json

import numpy as np

__all__ = ["CSV_FAMILIES", "MODEL_FAMILIES", "malformed_csv", "malformed_model"]

HEADER = "time,valve,speed,superheat,power"


def _base(rng: np.random.Generator, n: int) -> list[list[str]]:
    t = np.arange(n, dtype=float)
    valve = 40 + 2.0 * (t >= n // 4)
    speed = 55 + 5.0 * (t >= n // 2)
    sh = 8 - 0.05 * np.maximum(0, t - n // 4) + 0.05 * rng.standard_normal(n)
    pw = 1500 + 2.0 * np.maximum(0, t - n // 2) + 5 * rng.standard_normal(n)
    return [[f"{a:g}", f"{b:g}", f"{c:g}", f"{d:.6g}", f"{e:.6g}"] for a, b, c, d, e in zip(t, valve, speed, sh, pw)]


def _text(rows: list[list[str]], header: str = HEADER, sep: str = ",") -> str:
    return header + "\n" + "\n".join(sep.join(r) for r in rows) + "\n"


def _cell(rng: np.random.Generator, rows: list[list[str]], value: str) -> None:
    rows[int(rng.integers(len(rows)))][int(rng.integers(1, 5))] = value


def _csv_numbers(rng, rows):
    _cell(rng, rows, str(rng.choice(["1_000", "\u0664\u0662", "0x10", "1e400", "-inf", "NaN", "TRUE", "12,5",
                                     "1.2.3", "\u00a01500", "1500\u200b", "+-3", "--", "∞", "1e-400", "0b11"])))


def _csv_ragged(rng, rows):
    r = rows[int(rng.integers(len(rows)))]
    if rng.random() < 0.5:
        r.append(str(rng.integers(100)))
    else:
        del r[int(rng.integers(1, len(r)))]


def _csv_header(rng, rows):
    names = HEADER.split(",")
    k = int(rng.integers(5))
    choice = rng.integers(5)
    if choice == 0:
        names[k] = names[(k + 1) % 5]  # a name twice
    elif choice == 1:
        names[k] = names[k].upper()
    elif choice == 2:
        names[k] = " " + names[k] + "\t"
    elif choice == 3:
        names[k] = "x" * int(rng.integers(10, 200_000))
    else:
        names.insert(k, "")
    return ",".join(names)


def _csv_truncate(rng, text: str) -> str:
    return text[:int(rng.integers(0, len(text)))]


def _csv_bytes(rng, text: str) -> bytes:
    data = bytearray(text.encode())
    for _ in range(int(rng.integers(1, 6))):
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
    return bytes(data)


def _csv_time(rng, rows):
    k = int(rng.integers(1, len(rows)))
    choice = rng.integers(6)
    if choice == 0:
        rows[k][0] = rows[k - 1][0]  # a repeated time
    elif choice == 1:
        rows[k][0] = str(float(rows[k][0]) + rng.uniform(-0.4, 0.4))  # jitter
    elif choice == 2:
        del rows[k:k + int(rng.integers(1, 50))]  # missing rows
    elif choice == 3:
        rows[k][0] = "2026-03-01T12:00:00+01:00"
    elif choice == 4:
        rows[k][0] = ""
    else:
        for r in rows:
            r[0] = f"2026-03-01 12:{int(float(r[0])) // 60 % 60:02d}:{int(float(r[0])) % 60:02d}"


def _csv_gap(rng, rows):
    a = int(rng.integers(len(rows)))
    for r in rows[a:a + int(rng.integers(1, len(rows)))]:
        r[int(rng.integers(1, 5))] = rng.choice(["", "nan", "NA"])


def _csv_spike(rng, rows):
    _cell(rng, rows, str(rng.choice(["1e308", "-1e308", "999999", "0", "1e30"])))


def _csv_encoding(rng, text: str) -> bytes:
    return text.encode(str(rng.choice(["utf-16", "utf-32", "latin-1", "cp1252"])), errors="replace") + \
        ("é".encode("latin-1") if rng.random() < 0.5 else b"")


def _csv_delimiter(rng, rows):
    return str(rng.choice([";", "\t", "|", " "]))


CSV_FAMILIES = ("numbers", "ragged", "header", "truncate", "bytes", "time", "gap", "spike", "encoding",
                "delimiter", "empty", "huge-cell", "short")


def malformed_csv(rng: np.random.Generator) -> tuple[bytes, str]:
    """One malformed (or merely unusual) CSV record of a step-test shape, and its family."""
    family = str(rng.choice(CSV_FAMILIES))
    rows = _base(rng, int(rng.integers(40, 400)))
    header, sep = HEADER, ","
    if family == "numbers":
        for _ in range(int(rng.integers(1, 4))):
            _csv_numbers(rng, rows)
    elif family == "ragged":
        _csv_ragged(rng, rows)
    elif family == "header":
        header = _csv_header(rng, rows)
    elif family == "time":
        _csv_time(rng, rows)
    elif family == "gap":
        _csv_gap(rng, rows)
    elif family == "spike":
        _csv_spike(rng, rows)
    elif family == "delimiter":
        sep = _csv_delimiter(rng, rows)
        header = header.replace(",", sep)
    elif family == "huge-cell":
        _cell(rng, rows, "9" * int(rng.integers(1000, 3_000_000)))
    elif family == "short":
        rows = rows[:int(rng.integers(0, 4))]
    text = _text(rows, header, sep) if family != "empty" else str(rng.choice(["", "\n", HEADER, "\n\n\n"]))
    if family == "truncate":
        return _csv_truncate(rng, text).encode(), family
    if family == "bytes":
        return _csv_bytes(rng, text), family
    if family == "encoding":
        return _csv_encoding(rng, text), family
    return text.encode(), family


MODEL_FAMILIES = ("string", "bool", "null", "nan", "deep", "bigint", "duplicate", "delay", "dt", "shape",
                  "missing", "truncate", "bytes", "encoding", "states")


def malformed_model(rng: np.random.Generator, model: dict) -> tuple[bytes, str]:
    """One malformed model file made from the valid ``model`` mapping, and its family."""
    family = str(rng.choice(MODEL_FAMILIES))
    obj = json.loads(json.dumps(model))
    key = str(rng.choice(["A", "B", "C", "D"]))
    text = None
    if family in ("string", "bool", "null"):
        obj[key][0][0] = {"string": "0.5", "bool": True, "null": None}[family]
    elif family == "nan":
        text = json.dumps(obj).replace('"dt": ', '"dt": NaN, "x": ', 1)
    elif family == "deep":
        d = int(rng.integers(100, 100_000))
        text = json.dumps(obj)[:-1] + ', "x": ' + "[" * d + "]" * d + "}"
    elif family == "bigint":
        text = json.dumps(obj).replace('"dt": ', '"dt": ' + "9" * int(rng.integers(31, 5000)) + ', "y": ', 1)
    elif family == "duplicate":
        text = json.dumps(obj)[:-1] + ', "format": "evil"}'
    elif family == "delay":
        obj["output_delay"][0] = float(rng.choice([1e6, 1e300, -1, 0.5, 1e308]))
    elif family == "dt":
        obj["dt"] = rng.choice([0, -1, 1e300, "1", True])
        obj["dt"] = obj["dt"].item() if hasattr(obj["dt"], "item") else obj["dt"]
    elif family == "shape":
        obj[key] = obj[key][:-1] if len(obj[key]) > 1 else [[1.0, 2.0, 3.0]]
    elif family == "missing":
        del obj[str(rng.choice(list(obj)))]
    elif family == "states":
        n = int(rng.integers(2001, 2200))
        obj.update(A=[[0.0] * n for _ in range(n)])  # a zero model far larger than any identified
    text = json.dumps(obj) if text is None else text
    if family == "truncate":
        text = text[:int(rng.integers(len(text)))]
    if family == "bytes":
        data = bytearray(text.encode())
        for _ in range(int(rng.integers(1, 6))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        return bytes(data), family
    if family == "encoding":
        return text.encode(str(rng.choice(["utf-16", "utf-32"]))), family
    return text.encode(), family
