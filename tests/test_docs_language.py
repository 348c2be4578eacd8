"""The docs speak to users about the project, never about how the work was organised."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"),
               *(ROOT / "leaderboards").glob("*.md")])
# phrases about the tracker, the people or the sittings behind the work
BANNED = re.compile(r"\b(the|this|that) issue\b|\bissue #?\d+|\banother developer\b|"
                    r"\bwhat was asked\b|\b(over|in) two sessions\b|\bthe lead\b|\bSPEC\.md\b|"
                    r"\bshared/|\bsessions?\b|\btuning job\b|\b(\d+|two)-minute target\b|"
                    r"\bdB asked\b|\bnot yet committed\b", re.IGNORECASE)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_doc_speaks_of_the_work_behind_it(path):
    hits = [f"{path.name}:{i}: {line.strip()}"
            for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
            if BANNED.search(line)]
    assert not hits, "\n".join(hits)
