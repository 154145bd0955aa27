"""The test models ship with the repository: a fresh clone (no ../shared beside it) runs the
whole suite. Every model is listed in tests/models/README.md with its source and terms, with
the facet count it has, and no test or benchmark reads a model from outside the repository."""

from __future__ import annotations

import re
import struct

from conftest import MODELS, REPO


def _readme_rows() -> dict[str, int]:
    rows = {}
    for line in (MODELS / "README.md").read_text().splitlines():
        m = re.match(r"\| (\S+\.stl) \| ([\d,]+) \|", line)
        if m:
            rows[m.group(1)] = int(m.group(2).replace(",", ""))
    return rows


def test_every_model_is_listed_with_its_facet_count():
    files = sorted(p.name for p in MODELS.glob("*.stl"))
    rows = _readme_rows()
    assert files and sorted(rows) == files
    for name, facets in rows.items():
        header = (MODELS / name).read_bytes()[80:84]
        assert struct.unpack("<I", header)[0] == facets, name


def test_nothing_reads_models_from_outside_the_repository():
    outside = re.compile(r"""\.\./shared|parents\[2\]\s*/\s*["']shared|parent\s*/\s*["']shared""")
    offenders = [f"{path.relative_to(REPO)}:{n}"
                 for folder in ("tests", "benchmarks")
                 for path in sorted((REPO / folder).rglob("*.py"))
                 for n, line in enumerate(path.read_text().splitlines(), 1)
                 if outside.search(line) and path.name != "test_models.py"]
    assert offenders == []
