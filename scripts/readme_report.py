"""Regenerate the README's evaluation block from a `karl eval all` report folder (no hand-typed numbers).

    .venv/bin/python scripts/readme_report.py [docs/eval/report]
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from karl.eval.report import update_readme  # noqa: E402

if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "eval" / "report"
    update_readme(ROOT / "README.md", out, str(out.resolve().relative_to(ROOT)))
