"""The README stays short, and the links of the README and docs/ resolve inside the repository."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def broken_links(md: pathlib.Path) -> list[str]:
    return [t for t in LINK.findall(md.read_text())
            if not t.startswith(("http://", "https://", "mailto:"))
            and not (md.parent / t).resolve().exists()]


def test_broken_links_are_found(tmp_path):
    (tmp_path / "there.md").write_text("x")
    md = tmp_path / "a.md"
    md.write_text("[ok](there.md) [web](https://example.org) [gone](missing/file.png#top)")
    assert broken_links(md) == ["missing/file.png"]


def test_readme_is_short_and_every_link_resolves():
    readme = ROOT / "README.md"
    assert len(readme.read_text().splitlines()) <= 150
    for md in [readme, *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("notes/*/README.md"))]:
        assert not broken_links(md), f"{md.relative_to(ROOT)}: {broken_links(md)}"
