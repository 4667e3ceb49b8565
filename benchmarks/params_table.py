"""The README's parameter tables, generated from the stage dataclasses of
``pipeline/model/params.py``.

Each table sits between ``<!-- params:STAGE -->`` and ``<!-- /params:STAGE -->`` in README.md;
the defaults and the meanings (first paragraph of each attribute docstring) come from the
code, so edit the docstrings, not the README.

    python -m benchmarks.params_table           # rewrite README.md's tables
    python -m benchmarks.params_table --check   # exit 1 if README.md differs from the code
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from pipeline.model.params import STAGE_PARAMS, markdown_table

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(stage: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- params:{stage} -->\n).*?(\n<!-- /params:{stage} -->)", re.S)


def with_tables(text: str) -> str:
    """``text`` (the README) with every stage's table replaced by the generated one."""
    for stage, cls in STAGE_PARAMS.items():
        pattern = _block(stage)
        if not pattern.search(text):
            raise SystemExit(f"README.md: no <!-- params:{stage} --> … <!-- /params:{stage} -->")
        table = markdown_table(cls)
        text = pattern.sub(lambda m, t=table: m.group(1) + t + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 on a difference")
    a = ap.parse_args(argv)
    text = README.read_text()
    new = with_tables(text)
    if a.check:
        if new != text:
            print("README.md parameter tables differ from pipeline/model/params.py: run "
                  "python -m benchmarks.params_table", file=sys.stderr)
            return 1
        return 0
    if new != text:
        README.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
