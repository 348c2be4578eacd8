"""README's layout section names the package's real folders and modules, and all of them."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _layout_block() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Layout\n", 1)[1].split("\n## ", 1)[0]
    return section.split("```text\n", 1)[1].split("```", 1)[0]


def _entries(block: str) -> dict[str, set[str]]:
    """Folder of each layout line's leading name: top level, fblin_gym/ or baselines/."""
    out: dict[str, set[str]] = {"": set(), "fblin_gym": set(), "baselines": set()}
    parent = ""
    for line in block.splitlines():
        m = re.match(r"^( *)([A-Za-z_][\w.]*/?)\s", line + " ")
        if not m or not line.strip():
            continue
        indent, name = len(m.group(1)), m.group(2)
        if indent == 0:
            out[""].add(name.rstrip("/"))
            parent = name.rstrip("/") if name.endswith("/") else ""
        elif indent == 2 and parent in out:
            out[parent].add(name.rstrip("/"))
    return out


def test_layout_names_exist_and_cover_the_subpackages():
    entries = _entries(_layout_block())
    for name in entries[""]:
        assert (ROOT / name).exists(), f"README layout names {name}/, which does not exist"
    for parent in ("fblin_gym", "baselines"):
        for name in entries[parent]:
            assert (ROOT / parent / name).exists(), f"README layout names {parent}/{name}"
    subpackages = {p.name for p in (ROOT / "fblin_gym").iterdir()
                   if p.is_dir() and not p.name.startswith(("_", "."))}
    missing = subpackages - entries["fblin_gym"]
    assert not missing, f"README layout leaves out fblin_gym/{sorted(missing)}"


def test_layout_names_the_modules_it_describes():
    block = _layout_block()
    for module in re.findall(r"\b([a-z_]+\.py)\b", block):
        hits = [p for p in (ROOT / "fblin_gym").rglob(module)] + \
               [p for p in (ROOT / "baselines").rglob(module)]
        assert hits, f"README layout names {module}, which no package holds"
