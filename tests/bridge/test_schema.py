"""The JSON Schemas the recorder writes into the MCAP: object schemas (Foxglove needs one at the
top level), every field described, every number with its unit, and valid for what the wire
carries."""

import re

import jsonschema
import msgspec
import pytest

from gridswarm.bridge import messages as M
from gridswarm.bridge.recorder import Alive, Bad
from gridswarm.bridge.schema import FIELDS, json_schema

RECORDED = [*M.TYPES.values(), Alive, Bad]
UNIT = re.compile(r"\[[^\]]+\]")


def _numeric(prop: dict) -> bool:
    """A number, a list of numbers, or either of them or null."""
    if prop.get("type") in ("number", "integer"):
        return True
    if prop.get("type") == "array":
        return _numeric(prop.get("items", {}))
    return any(_numeric(p) for p in prop.get("anyOf", []))


def _objects(schema: dict):
    yield schema["title"], schema
    yield from schema.get("$defs", {}).items()


@pytest.mark.parametrize("typ", RECORDED, ids=lambda t: t.__name__)
def test_an_object_schema_with_every_field_described(typ):
    schema = json_schema(typ)
    assert schema["type"] == "object" and "$ref" not in schema and schema["title"] == typ.__name__
    jsonschema.Draft202012Validator.check_schema(schema)
    for name, obj in _objects(schema):
        for field, prop in obj["properties"].items():
            text = prop.get("description", "")
            assert text, f"{name}.{field} has no description"
            assert not _numeric(prop) or UNIT.search(text), f"{name}.{field}: no [unit] in {text!r}"


def test_every_description_names_a_field_there_is():
    used = set()
    for typ in RECORDED:
        for name, obj in _objects(json_schema(typ)):
            used |= set(obj["properties"]) | {f"{name}.{f}" for f in obj["properties"]}
    bases = {"Hop", "DsoMessage"}  # a base's fields are described for its subclasses
    stale = {k for k in FIELDS if k not in used and k.split(".")[0] not in bases}
    assert not stale, f"described but in no message: {sorted(stale)}"


def test_what_the_wire_carries_is_valid():
    """Encoded messages, with defaults, nulls and nested payloads, validate against their schema;
    a wrong type does not."""
    hop = dict(src=1, dst=0, origin=1, seq=3, t=0.5)
    out = M.AgentOut(
        "DG1",
        3,
        0.03,
        [
            M.Consensus("DG1", 3, 0.03, 1.0, 0.05, 0.01, 1.0),
            M.Incremental("DG1", 3, 0.03, 0.0, 0.0, 0.1, 0.0, 0.0, None, 0, "DG1", 0),
            M.Announce(**hop, capacity_pu=0.5, candidate=True, rooted=False, orphan_s=0.0),
            M.Ready(t=1.0, seq=2, step=1, connected=(1, 2)),
        ],
    )
    clock = M.Clock(3, 0.03, 1.7e9, 1.0, 0, 0, pcc=M.Pcc(0.03, 0.1, None, 0.0, 0.0, False), switches={"10-11": True})
    for msg in (out, clock, M.DsoStatus(1.0, "ACTING", 1, [0.5, None], [1], False)):
        jsonschema.validate(msgspec.json.decode(M.encode(msg)), json_schema(type(msg)))
    wrong = msgspec.json.decode(M.encode(clock)) | {"t": "0.03"}
    with pytest.raises(jsonschema.ValidationError, match="is not of type 'number'"):
        jsonschema.validate(wrong, json_schema(M.Clock))
