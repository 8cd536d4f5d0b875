"""Uploaded sensor documents that nest too deep, or that the layout refuses, get one sentence
(a 422), never a 500 or a validation dump."""

from __future__ import annotations

from typing import Any

import pytest

from app.errors import InvalidParameter
from app.sensors.documents import MAX_NESTING, nesting_depth
from app.sensors.ouster import layout_from_metadata
from app.sensors.velodyne import layout_from_calibration


def test_nesting_depth_counts_brackets() -> None:
    assert nesting_depth("") == 0
    assert nesting_depth(b'{"a": [1, {"b": [2]}]}') == 4
    assert nesting_depth("]]]") == 0


def _deep_mapping(levels: int) -> dict[str, Any]:
    root: dict[str, Any] = {}
    node = root
    for _ in range(levels):
        node["a"] = {}
        node = node["a"]
    return root


@pytest.mark.parametrize("metadata", [
    '{"a": ' + "[" * 2000 + "]" * 2000 + "}",
    _deep_mapping(3000),  # past the recursion limit of json.dumps
], ids=["text", "mapping"])
def test_deeply_nested_ouster_metadata(metadata: Any) -> None:
    with pytest.raises(InvalidParameter, match=f"nests more than {MAX_NESTING} levels"):
        layout_from_metadata(metadata)


@pytest.mark.parametrize("text", [
    "lasers: " + "[" * 5000 + "]" * 5000,
    "lasers:\n" + "- " * 3000 + "1\n",  # block sequences: no brackets, PyYAML recursion
], ids=["flow", "block"])
def test_deeply_nested_velodyne_calibration(text: str) -> None:
    with pytest.raises(InvalidParameter, match=f"nests more than {MAX_NESTING} levels"):
        layout_from_calibration(text)


def test_a_calibration_pydantic_refuses_gets_one_sentence() -> None:
    """16 lasers at one elevation: the layout's own check, as one line (no pydantic dump)."""
    text = "lasers:\n" + "".join(
        f"- {{laser_id: {k}, vert_correction: 0.1}}\n" for k in range(16))
    with pytest.raises(InvalidParameter) as info:
        layout_from_calibration(text)
    message = str(info.value)
    assert message == ("the Velodyne calibration is not a real one: beam elevations must be "
                       "distinct (one per beam)")


def test_first_error_is_one_clause_of_a_pydantic_error() -> None:
    from pydantic import BaseModel, Field, ValidationError

    from app.errors import first_error

    class M(BaseModel):
        model: str = Field(max_length=3)

    with pytest.raises(ValidationError) as info:
        M(model="toolong")
    assert first_error(info.value) == "model: String should have at most 3 characters"
    assert first_error(info.value, field=False) == "String should have at most 3 characters"
    assert first_error(ValueError("first line\nsecond")) == "first line"

