"""The scaling table and figure of `make bench` from rows as `benchmarks.scaling.measure`
writes them: a finished row, a quick run that settled, and rows that timed out."""

from __future__ import annotations

from benchmarks import scaling


def _row(n: int, *, bb_out: bool = False, quick: bool | None = True) -> dict:
    row = {"crossings": n, "bb_s": 10.0 * (1 + n), "bb_timed_out": bb_out, "artifacts_mb": 1.0,
           "classes": None if bb_out else 6 ** n, "quick_s": 5.0 + n, "quick_mb": 0.5,
           "dp_grid": "50 x 2*1440", "dp_s": 20.0, "dp_cost": 1.0, "multistart_s": 50.0,
           "multistart_starts": 1000, "multistart_cost": 1.1}
    if not bb_out:
        row.update(best_cost=1.0, gap=0.003, certified=True)
    if quick is None:
        row["quick_cost"] = None
    else:
        row.update(quick_cost=1.0, quick_gap=0.003, quick_settled=quick,
                   quick_same_class=not bb_out)
    return row


def test_the_table_and_figure_show_the_quick_runs(tmp_path):
    rows = [_row(0), _row(2), _row(4, quick=False), _row(8, bb_out=True),
            _row(12, bb_out=True, quick=None)]
    result = {"timeout_s": 600.0, "rows": rows,
              "growth": {k: scaling.growth(rows, k)
                         for k in ("bb_s", "quick_s", "multistart_s", "dp_s")}}
    text = "\n".join(scaling.lines(result))
    assert "1.000000, 0.300 % (settled, same class)" in text
    assert "(five steps ran, same class)" in text
    assert "| 12 | — | > 130 (stopped) |" in text  # bb timed out, and so did --quick
    assert result["growth"]["quick_s"] is not None and "bb --quick" in text
    scaling.figure(result, tmp_path / "scaling.png")
    assert (tmp_path / "scaling.png").stat().st_size > 1000
