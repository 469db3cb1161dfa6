"""The documentation's links and the repository paths it names exist.

Checked in ``README.md`` and every ``docs/**/*.md``:

* every relative Markdown link ``[text](path)`` / ``[text](path#anchor)`` / ``[text](#anchor)``
  (and image) names a file or folder of the repository, and its anchor, if any, one of the
  target's headings (GitHub's slugs);
* every **repository path** named in the text exists. A repository path is a token that starts
  with one of the repository's top-level folders followed by ``/`` (``orchestration/master.py``,
  ``deploy/make-certs.sh``, ``scenarios/paper_c1.toml``, ``tests/conformance/``), wherever it
  appears (prose, backticks, code blocks), and is not part of a longer path or a URL
  (``/opt/wmr-cosim/...``, ``https://.../docs/x.md``). A pytest node id's ``::test`` part and a
  ``:line`` suffix are dropped, a ``*`` is a glob that must match something, and a token with a
  ``<placeholder>`` is not checked. Paths relative to something else (``models/wmr/config.h``
  inside ``plant_fmu/``, a run's ``figures/``) do not start with a top-level folder and are not
  checked. The records in ``docs/history/`` name files as they were then: their links are
  checked, their paths are not.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
HISTORY = ROOT / "docs" / "history"

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.S | re.M)
INLINE_CODE = re.compile(r"(`+)(.+?)\1", re.S)
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t#]*$", re.M)
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def top_level_folders() -> list[str]:
    """The repository's tracked top-level folders (``orchestration``, ``.ci``, ...)."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return sorted({line.split("/", 1)[0] for line in files.splitlines() if "/" in line})


def path_pattern(folders: list[str]) -> re.Pattern:
    """A repository path: a top-level folder, ``/``, then path characters; not inside another path or URL."""
    alternatives = "|".join(re.escape(f) for f in sorted(folders, key=len, reverse=True))
    return re.compile(rf"(?<![\w./~:<>-])(?:{alternatives})/[\w./*<>{{}}:@-]*")   # @: systemd template units


def without_code(text: str) -> str:
    """``text`` with fenced blocks and inline code blanked (links in them are not links)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return INLINE_CODE.sub(lambda m: " " * len(m.group(0)), text)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: inline markup dropped, lower case, punctuation removed, spaces to ``-``."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # a link: its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file, with GitHub's ``-1``, ``-2`` for repeated ones."""
    seen: dict[str, int] = {}
    found = set()
    for match in HEADING.finditer(FENCE.sub("", path.read_text(encoding="utf-8"))):
        base = slug(match.group(2))
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def relative_links(path: Path) -> list[str]:
    """The targets of the relative links of a Markdown file (no URLs, no mail addresses)."""
    return [target for target in LINK.findall(without_code(path.read_text(encoding="utf-8")))
            if not SCHEME.match(target) and not target.startswith("//")]


def broken_link(source: Path, target: str) -> str | None:
    """Why the link ``target`` of ``source`` is broken, or None when it is not."""
    file_part, _, anchor = target.partition("#")
    destination = (source.parent / file_part).resolve() if file_part else source
    if not destination.exists():
        return f"{target}: no such file"
    if ROOT not in destination.parents and destination != ROOT:
        return f"{target}: outside the repository"
    if anchor:
        if destination.is_dir() or destination.suffix != ".md":
            return f"{target}: an anchor into something that is not a Markdown file"
        if anchor not in anchors(destination):
            return f"{target}: no heading with anchor #{anchor} in {destination.relative_to(ROOT)}"
    return None


def named_paths(text: str, pattern: re.Pattern) -> list[str]:
    """The repository paths a text names, as written (trailing punctuation dropped)."""
    found = []
    for match in pattern.finditer(text):
        token = match.group(0).split("::", 1)[0]
        token = re.sub(r":\d+(-\d+)?$", "", token).rstrip(".,;:)")
        if "<" in token or "{" in token:
            continue
        found.append(token)
    return found


def missing_path(token: str) -> bool:
    """True when ``token`` names nothing in the repository (a glob: matches nothing)."""
    if "*" in token:
        return not any(ROOT.glob(token.rstrip("/")))
    return not (ROOT / token).exists()


def _doc_id(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_every_relative_link_and_anchor_resolves(doc):
    broken = [why for target in relative_links(doc) if (why := broken_link(doc, target))]
    assert not broken, f"{_doc_id(doc)}: " + "; ".join(broken)


@pytest.mark.parametrize("doc", [d for d in DOCS if HISTORY not in d.parents], ids=_doc_id)
def test_every_repository_path_named_exists(doc):
    pattern = path_pattern(top_level_folders())
    missing = sorted({token for token in named_paths(doc.read_text(encoding="utf-8"), pattern)
                      if missing_path(token)})
    assert not missing, f"{_doc_id(doc)} names paths that do not exist: {', '.join(missing)}"


def test_the_rules_find_what_they_should():
    # the checks are not vacuous: the README's links and paths are found, and the rules tell
    # a broken link, a missing anchor and a missing path from good ones
    readme = ROOT / "README.md"
    assert "docs/protocol.md" in relative_links(readme)
    pattern = path_pattern(top_level_folders())
    assert {"deploy/make-certs.sh", "examples/laws/", "tests/conformance/"} <= set(
        named_paths(readme.read_text(encoding="utf-8"), pattern))
    text = ("see `orchestration/run.py`, tests/conformance/test_conformance.py::test_x and "
            "`scenarios/paper_c1.toml`, not /opt/x/orchestration/y.py, https://h/docs/z.md or "
            "`docs/<name>.md`; tests/test_*.py and orchestration/nothing_here.py.")
    assert named_paths(text, pattern) == ["orchestration/run.py", "tests/conformance/test_conformance.py",
                                          "scenarios/paper_c1.toml", "tests/test_*.py",
                                          "orchestration/nothing_here.py"]
    assert [missing_path(t) for t in named_paths(text, pattern)] == [False, False, False, False, True]
    protocol = ROOT / "docs" / "protocol.md"
    assert "54-sealing" in anchors(protocol) and "9-transport-choices" in anchors(protocol)
    assert broken_link(readme, "docs/protocol.md#54-sealing") is None
    assert "no heading" in broken_link(readme, "docs/protocol.md#no-such-section")
    assert "no such file" in broken_link(readme, "docs/no-such-page.md")
    assert slug("The `health` reply, §4.5 (v3)") == "the-health-reply-45-v3"
