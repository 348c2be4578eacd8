"""The committed studies page is rendered from the committed records."""

from pathlib import Path

from baselines import studies


def test_studies_page_matches_records():
    page = Path(studies.PAGE).read_text()
    assert page == studies.render()
    assert "Table 3.3" in page and "feedthrough" in page.lower()
