"""The documentation stands on its own: every setting documented, no path outside the repo."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from app.core.config import Settings

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".md", ".py", ".sh", ".toml", ".yaml", ".yml", ".js", ".html", ".cpp", ".ini"}


def _tracked_files() -> list[Path]:
    listing = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    return [ROOT / name for name in listing if Path(name).suffix in TEXT_SUFFIXES]


def test_every_setting_is_documented() -> None:
    page = (ROOT / "docs/operators/configuration.md").read_text()
    missing = [
        f"EXOTWIN_{name.upper()}"
        for name in Settings.model_fields
        if f"`EXOTWIN_{name.upper()}`" not in page
    ]
    assert not missing, f"settings missing from docs/operators/configuration.md: {missing}"


def test_no_file_points_outside_the_repository() -> None:
    outside = re.compile(r"\.\./shared|seed-paper\.txt|\bdesign\.md\b")
    offenders = []
    for path in _tracked_files():
        if path.name == "test_docs.py":
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if outside.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:80]}")
    assert not offenders, "files refer to material outside the repository:\n" + "\n".join(offenders)


def test_docs_nav_lists_every_page() -> None:
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = sorted(p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md"))
    unlisted = [page for page in pages if page not in nav]
    assert not unlisted, f"pages not in mkdocs.yml nav: {unlisted}"
