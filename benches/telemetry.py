"""Telemetry throughput: `ctl.telemetry()` for 1 M SEE records, and the conversion it does
(the core's rows to a numpy structured array) beside the per-field copy it replaced, in the same
run on the same rows. Prints records/s and the ratio.

    python benches/telemetry.py            # 1 M records (4000 s of the SEE on the virtual clock)
    python benches/telemetry.py --records 200000
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import softforce as sf
from softforce.telemetry import _SCALARS, dtype_for, to_structured


def per_field_copy(rows: np.ndarray, fields: list) -> np.ndarray:
    """The previous conversion: a new array, filled one field at a time (ints converted)."""
    plain = np.dtype(
        [
            (name, np.int64 if kind == "int" else np.float64)
            if name in _SCALARS
            else (name, np.int64 if kind == "int" else np.float64, (length,))
            for name, _offset, length, kind in fields
        ]
    )
    out = np.empty(rows.shape[0], dtype=plain)
    for name, offset, length, kind in fields:
        column = rows[:, offset : offset + length]
        if name in _SCALARS:
            column = column[:, 0]
        if kind == "int":  # the slots hold the integers' bits now; the old rows held numbers
            column = column.view(np.int64)
        out[name] = column
    return out


def best_of(fn, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", type=int, default=1_000_000)
    args = parser.parse_args()
    seconds = args.records / 250.0
    cfg = sf.ControllerConfig.see_paper()
    cfg.telemetry_capacity = args.records + 1000
    with sf.Controller(cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(seconds)
        fields = ctl._fields
        t0 = time.perf_counter()
        rows = ctl._running().telemetry()  # the core's rows: the one copy out of the ring
        take_s = time.perf_counter() - t0
    n = rows.shape[0]
    view_s = best_of(lambda: to_structured(rows, fields))
    copy_s = best_of(lambda: per_field_copy(rows, fields))
    a, b = to_structured(rows, fields), per_field_copy(rows, fields)
    assert all(np.array_equal(a[f], b[f], equal_nan=True) for f in a.dtype.names), "disagree"
    record_b = dtype_for(fields).itemsize
    print(f"{n} SEE records of {record_b} B ({n * record_b / 1e6:.0f} MB)")
    print("| step | time (s) | records/s |")
    print("|---|---|---|")
    rows_out = [
        ("take the rows out of the core (Rust: the drained buffer, handed over)", take_s),
        ("rows -> structured array, now (a view)", view_s),
        ("rows -> structured array, before (per-field copy)", copy_s),
    ]
    for what, took in rows_out:
        print(f"| {what} | {took:.6f} | {n / took:,.0f} |")
    total_now, total_before = take_s + view_s, take_s + copy_s
    print(
        f"| ctl.telemetry() in all, now / before | {total_now:.4f} / {total_before:.4f} | "
        f"{n / total_now:,.0f} / {n / total_before:,.0f} |"
    )
    print(
        f"conversion: {copy_s / view_s:,.0f}x faster; telemetry() in all: "
        f"{total_before / total_now:.1f}x"
    )


if __name__ == "__main__":
    main()
