"""The repository stands on its own: no tracked file points at material outside it.

The project was written beside notes that a clone does not have (a folder of shared notes next to
the repository); what they state now lives in docs/references.md. This test keeps pointers to
them from coming back. Each pattern is spelled in two pieces so that this file does not match it.
"""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE_POINTERS = [
    "../" + "shared/",
    "shared/" + "seeds",
    "shared/" + "hole_hard",
    "REFERENCE" + ".md",
    "STYLE" + ".md",
]


def tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    return [ROOT / name for name in listing.stdout.decode().split("\0") if name]


def test_no_tracked_file_points_outside_the_repository():
    problems = []
    for path in tracked_files():
        if not path.is_file():  # deleted in the work tree but not yet in the index
            continue
        data = path.read_bytes()
        for pattern in OUTSIDE_POINTERS:
            at = data.find(pattern.encode())
            if at != -1:
                line = data.count(b"\n", 0, at) + 1
                problems.append(f"{path.relative_to(ROOT)}:{line}: mentions {pattern}")
    assert not problems, "\n".join(problems)


def test_the_references_page_exists_and_has_its_sections():
    text = (ROOT / "docs" / "references.md").read_text(encoding="utf-8")
    for number in range(1, 8):
        assert f"\n## {number}. " in text, f"docs/references.md lacks section {number}"
