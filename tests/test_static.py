"""The page's scripts share one global scope (classic ``<script defer>`` tags): a name
declared at the top level of two files either stops the second file (``const``/``let``/
``class``: "Identifier has already been declared") or silently replaces the first one's
function (``function``), so a helper of one panel changes the numbers of another."""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

STATIC = Path(__file__).resolve().parents[1] / "static"
TOP_LEVEL = re.compile(
    r"^(?:async\s+)?(?:function\s*\*?\s*|const\s+|let\s+|var\s+|class\s+)([A-Za-z_$][\w$]*)",
    re.M,
)


def _page_scripts() -> list[Path]:
    html = (STATIC / "index.html").read_text()
    names = re.findall(r'<script[^>]+src="/static/([^"]+\.js)"', html)
    assert names, "index.html loads no script from /static/"
    return [STATIC / name for name in names]


def test_every_script_the_page_loads_exists():
    for path in _page_scripts():
        assert path.is_file(), f"index.html loads {path.name}, which is not in static/"


def test_no_top_level_name_is_declared_by_two_scripts_or_twice_in_one():
    seen: dict[str, list[str]] = defaultdict(list)
    for path in _page_scripts():
        for match in TOP_LEVEL.finditer(path.read_text()):
            line = path.read_text().count("\n", 0, match.start()) + 1
            seen[match.group(1)].append(f"{path.name}:{line}")
    clashes = {name: where for name, where in seen.items() if len(where) > 1}
    assert not clashes, f"top-level names declared more than once: {clashes}"


def test_the_check_sees_a_clash():
    text = "function fmt(x) {}\nconst state = {};\nasync function load() {}\n"
    assert [m.group(1) for m in TOP_LEVEL.finditer(text)] == ["fmt", "state", "load"]
