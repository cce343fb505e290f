"""Every relative link in README.md and docs/*.md reaches a file, and every #anchor a heading.

The reference lives in docs/ and the README links into it; outside implementers follow
those links, so a section renamed or moved must not leave a link pointing at nothing.
Anchors follow GitHub's rule (lowercase, punctuation dropped, spaces to hyphens, -1, -2
for repeats), since that is where the documents are read.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCS = [REPO_ROOT / 'README.md', *sorted((REPO_ROOT / 'docs').glob('*.md'))]

_LINK = re.compile(r'(?<!!)\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+"[^"]*")?\)')
_FENCE = re.compile(r'^\s*(```|~~~)')


def _prose(text: str) -> str:
    """The text with fenced and indented code blocks and inline code spans blanked
    (newlines kept, so line numbers still count; a link may span lines)."""
    out, fence = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            fence = not fence
            out.append('')
        elif fence or line.startswith('    ') and not line.lstrip().startswith(('-', '*', '|')):
            out.append('')
        else:
            out.append(re.sub(r'`[^`]*`', lambda m: ' ' * len(m.group()), line))
    return '\n'.join(out)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text."""
    text = re.sub(r'\[([^\]]*)\]\([^)]*\)', r'\1', heading)    # a link in a heading: its text
    text = text.strip().lower()
    text = re.sub(r'[^\w\- ]', '', text)                          # \w keeps letters, digits, _
    return text.replace(' ', '-')


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    result = set()
    fence = False
    for line in path.read_text().splitlines():
        if _FENCE.match(line):
            fence = not fence
            continue
        match = re.match(r'#{1,6} (.*?)\s*#*\s*$', line)
        if fence or not match:
            continue
        base = slug(match.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        result.add(base if n == 0 else f'{base}-{n}')
    return result


def links(path: Path) -> list[tuple[int, str]]:
    prose = _prose(path.read_text())
    return [(prose.count('\n', 0, m.start()) + 1, m.group(1)) for m in _LINK.finditer(prose)]


def test_slug_follows_github() -> None:
    assert slug('Shape reconstruction (`shape_node`)') == 'shape-reconstruction-shape_node'
    assert slug('Parameters (`config/drive_node.yaml`)') == 'parameters-configdrive_nodeyaml'
    assert slug('ctsdr bringup sim|lab') == 'ctsdr-bringup-simlab'
    assert slug('1. Transport') == '1-transport'


@pytest.mark.parametrize('doc', DOCS, ids=lambda p: p.relative_to(REPO_ROOT).as_posix())
def test_every_relative_link_and_anchor_exists(doc: Path) -> None:
    broken = []
    for number, target in links(doc):
        if re.match(r'[a-z][a-z0-9+.-]*:', target):       # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition('#')
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if not dest.exists():
            broken.append(f'{doc.name}:{number}: {target}: no such file')
        elif anchor and dest.suffix == '.md' and anchor not in anchors(dest):
            broken.append(f'{doc.name}:{number}: {target}: no heading #{anchor} in {dest.name}')
    assert not broken, '\n'.join(broken)


def test_readme_indexes_every_document() -> None:
    """A document the README does not list is one nobody finds."""
    linked = {(REPO_ROOT / target.partition('#')[0]).resolve()
              for _, target in links(REPO_ROOT / 'README.md') if target.startswith('docs/')}
    missing = [p.name for p in DOCS[1:] if p.resolve() not in linked]
    assert not missing, f'docs not linked from README.md: {missing}'
