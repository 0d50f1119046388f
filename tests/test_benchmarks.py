"""The benchmark scripts' bookkeeping (their measurements are BENCHMARKS.md's, not the tests')."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from wide_gaps import merged_rows  # noqa: E402


def test_a_second_call_with_one_label_adds_its_rows_and_other_settings_replace_them():
    """A second ``--only`` call with the same label wrote only its own rows, and the first call's
    row of fr3_cabinet58 at stride 4 was lost (session 27)."""
    settings = {"matcher": "aliked", "code": "/tmp/before", "reused": "", "config": ""}
    earlier = {**settings, "rows": [{"sequence": "cab58-s4", "ate_rmse_m": 0.06}, {"sequence": "cab58-s5", "x": 1}]}
    rows, kept = merged_rows(earlier, settings, [{"sequence": "cab58-s5", "x": 2}])
    assert kept == ["cab58-s4"] and rows == [earlier["rows"][0], {"sequence": "cab58-s5", "x": 2}]
    other = {**settings, "matcher": "sift"}  # another matcher's rows are not this label's any more
    assert merged_rows(earlier, other, [{"sequence": "cab58-s5", "x": 2}]) == ([{"sequence": "cab58-s5", "x": 2}], [])
    assert merged_rows(None, settings, []) == ([], [])
