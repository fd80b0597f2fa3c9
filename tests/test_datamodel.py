"""The data model: channel registry, typed manifest, schema v2, and the bytes the redesign kept."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import make_convert_digests as digests  # noqa: E402

FIXTURE = REPO / "tests" / "data" / "convert_digests_v1.json"


@pytest.fixture(scope="module")
def digest_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture's synthetic world, regenerated with today's code."""
    fixture = json.loads(FIXTURE.read_text())
    return digests.make_world(tmp_path_factory.mktemp("dm") / "world", fixture["world"])


@pytest.mark.parametrize("name", sorted(json.loads(FIXTURE.read_text())["conversions"]))
def test_conversion_keeps_the_tensor_bytes_of_schema_v1(
    digest_world: Path, tmp_path: Path, name: str
) -> None:
    """Every tensor value the schema-v1 code wrote (tools/make_convert_digests.py) is unchanged."""
    expected = json.loads(FIXTURE.read_text())["conversions"][name]
    got = digests.tensor_digests(
        digests.convert(digest_world, tmp_path / name, expected["options"])
    )
    assert sorted(got) == sorted(expected["rows"])
    for key, columns in expected["rows"].items():
        assert {c: got[key][c] for c in columns} == columns, key
