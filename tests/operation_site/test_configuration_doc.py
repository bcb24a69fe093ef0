"""Every environment variable the code reads is documented in docs/configuration.md (one page for all)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_telecath_variable_is_documented() -> None:
    doc = (ROOT / "docs" / "configuration.md").read_text()
    used: set[str] = set()
    for path in (ROOT / "app").rglob("*.py"):
        used |= set(re.findall(r"\bTELECATH_[A-Z][A-Z0-9_]*[A-Z0-9]\b", path.read_text()))
    missing = sorted(v for v in used if f"`{v}`" not in doc)
    assert not missing, f"document these in docs/configuration.md: {missing}"
