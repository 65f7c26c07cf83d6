"""The rules of Foxglove's JSON-schema parser, as checks: what a ``jsonschema`` channel must be for Foxglove to show it.

Foxglove turns a channel's JSON Schema into message definitions field by
field, and refuses the whole channel at the first field it cannot map. It
reads, for every property of an object:

- ``oneOf`` only as a list of numeric constants (each with a ``title``);
- otherwise exactly one ``type`` string: ``boolean``, ``string`` (plain, or
  ``contentEncoding: base64``), ``number``, ``integer``, ``object`` (which needs
  ``properties``) or ``array`` (whose ``items`` has one such type, not another
  array).

So ``"type": ["number", "null"]``, ``anyOf``, ``$ref``, ``prefixItems``, maps
(objects through ``additionalProperties`` without ``properties``) and ``null``
are refused. :func:`schema_problems` lists every violation of a schema;
:func:`value_problems` checks that a message is what its schema says (no
``null`` where the schema promises a number, no missing ``properties``).
"""

from __future__ import annotations

from collections.abc import Mapping

SCALAR_TYPES = ("boolean", "string", "number", "integer")
FIELD_TYPES = (*SCALAR_TYPES, "object", "array")
REFUSED_KEYWORDS = ("anyOf", "allOf", "$ref", "prefixItems", "not", "if")


def schema_problems(schema: Mapping[str, object], where: str = "$") -> list[str]:
    """Every reason Foxglove's parser would refuse ``schema`` (a root object schema); empty when it parses."""
    if schema.get("type") != "object":
        return [f"{where}: the root must be \"type\": \"object\", got {schema.get('type')!r}"]
    return _object_problems(schema, where)


def _object_problems(schema: Mapping[str, object], where: str) -> list[str]:
    properties = schema.get("properties")
    if not isinstance(properties, Mapping):
        return [f"{where}: an object needs \"properties\" (maps through additionalProperties are refused)"]
    problems = []
    for name, field in properties.items():
        path = f"{where}.{name}"
        if not isinstance(field, Mapping):
            problems.append(f"{path}: a field schema must be an object")
        else:
            problems += _field_problems(field, path)
    return problems


def _field_problems(field: Mapping[str, object], where: str) -> list[str]:
    refused = [keyword for keyword in REFUSED_KEYWORDS if keyword in field]
    if refused:
        return [f"{where}: {', '.join(refused)} refused"]
    alternatives = field.get("oneOf")
    if alternatives is not None:
        if not isinstance(alternatives, list) or not all(
            isinstance(a, Mapping) and isinstance(a.get("const"), (int, float)) and not isinstance(a.get("const"), bool)
            and isinstance(a.get("title"), str) for a in alternatives
        ):
            return [f"{where}: oneOf is read only as numeric constants with titles"]
        return []
    kind = field.get("type")
    if kind not in FIELD_TYPES:
        return [f"{where}: needs exactly one type string of {FIELD_TYPES}, got {kind!r}"]
    if kind == "string" and field.get("contentEncoding") not in (None, "base64"):
        return [f"{where}: contentEncoding {field.get('contentEncoding')!r} refused"]
    if kind == "object":
        return _object_problems(field, where)
    if kind == "array":
        items = field.get("items")
        if not isinstance(items, Mapping) or any(keyword in items for keyword in REFUSED_KEYWORDS):
            return [f"{where}: an array needs \"items\" with one type"]
        if items.get("type") not in (*SCALAR_TYPES, "object"):
            return [f"{where}[]: array items need one type of {(*SCALAR_TYPES, 'object')}, got {items.get('type')!r}"]
        if items.get("type") == "object":
            return _object_problems(items, f"{where}[]")
    return []


def value_problems(schema: Mapping[str, object], value: object, where: str = "$") -> list[str]:
    """Where ``value`` (a decoded JSON message) differs from ``schema``: nulls, wrong types, unknown fields."""
    kind = schema.get("type")
    if value is None:
        return [f"{where}: null (an absent value must be left out)"]
    if "oneOf" in schema:
        return [] if isinstance(value, (int, float)) and not isinstance(value, bool) else [f"{where}: not a number"]
    expected: dict[str, type | tuple[type, ...]] = {"boolean": bool, "string": str, "number": (int, float), "integer": int, "object": dict, "array": list}
    python_type = expected.get(str(kind))
    if python_type is None or not isinstance(value, python_type) or (
            kind in ("number", "integer") and isinstance(value, bool)):
        return [f"{where}: {type(value).__name__} where the schema says {kind!r}"]
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        assert isinstance(properties, Mapping)
        problems = [f"{where}.{name}: not in the schema" for name in value if name not in properties]
        for name, item in value.items():
            if name in properties:
                problems += value_problems(properties[name], item, f"{where}.{name}")
        return problems
    if isinstance(value, list):
        items = schema.get("items")
        assert isinstance(items, Mapping)
        return [problem for i, item in enumerate(value) for problem in value_problems(items, item, f"{where}[{i}]")]
    return []
