"""The committed studies page is rendered from the committed records."""

from pathlib import Path

from baselines import studies


def test_studies_page_matches_records():
    page = Path(studies.COMMITTED_PAGE).read_text()
    assert page == studies.render()
    assert studies.render(studies.COMMITTED) == page
    assert "Table 3.3" in page and "feedthrough" in page.lower()


def test_render_only_writes_under_runs_not_the_committed_page(tmp_path, monkeypatch):
    before = Path(studies.COMMITTED_PAGE).read_bytes()
    monkeypatch.chdir(tmp_path)
    assert studies.main(["--render-only"]) == 0
    page = (tmp_path / "runs" / "studies" / "studies.md").read_text()
    assert page.startswith("# Thesis studies")
    assert "| complete |" not in page  # no records in the fresh folder
    assert Path(studies.COMMITTED_PAGE).read_bytes() == before
