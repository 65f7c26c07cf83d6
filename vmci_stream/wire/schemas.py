"""JSON Schema files of the wire messages, generated from their msgspec structs in the form Foxglove reads.

msgspec's schemas use ``$ref``, ``anyOf`` with ``null`` for optional
fields, and maps; Foxglove's parser refuses all three
(:mod:`vmci_stream.wire.foxglove_rules`). :func:`schema_of` therefore inlines
the references and turns ``X | None`` into ``X`` (the messages leave absent
values out instead of writing null), and fails on anything else it cannot
express. ``python -m vmci_stream.wire.schemas [DIR]`` rewrites the schema files
(``schemas/`` in a checkout, installed as package data with the library);
``tests/test_messages.py`` fails when they are stale. MCAP recordings embed
the same schemas in their channels.
"""

from __future__ import annotations

import argparse
import inspect
import json
from collections.abc import Mapping
from pathlib import Path

import msgspec

from vmci_stream.wire.foxglove_rules import schema_problems
from vmci_stream.wire.frames import FrameRecord
from vmci_stream.wire.messages import JSON_MESSAGES

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_DIR = Path(__file__).resolve().parent / "json_schemas"
"""Where the schema files are: package data of the library (``schemas/`` in a checkout links here)."""

MODELS: dict[str, type[msgspec.Struct]] = {"frame": FrameRecord, **JSON_MESSAGES}
"""Schema name -> struct; the frame's schema describes its JSON form (the one MCAP files store)."""


class SchemaFormError(ValueError):
    """A struct whose JSON Schema cannot be put in the form Foxglove reads (a map, a union, a tuple ...)."""


def _foxglove_form(node: Mapping[str, object], definitions: Mapping[str, Mapping[str, object]],
                   where: str) -> dict[str, object]:
    node = dict(node)
    reference = node.pop("$ref", None)
    if isinstance(reference, str):
        node = {**definitions[reference.rsplit("/", 1)[-1]], **node}
    alternatives = node.pop("anyOf", None)
    if isinstance(alternatives, list):
        present = [a for a in alternatives if a != {"type": "null"}]
        if len(present) != 1 or len(alternatives) != 2:
            raise SchemaFormError(f"{where}: a union other than X | None ({alternatives})")
        if node.get("default", None) is not None:
            raise SchemaFormError(f"{where}: an optional field must default to None")
        node.pop("default", None)
        node = {**_foxglove_form(present[0], definitions, where), **node}
    if isinstance(description := node.get("description"), str):
        # msgspec 0.21 writes a docstring as it is, indentation and all; later ones clean it: stable files.
        node["description"] = inspect.cleandoc(description)
    values = [node["const"]] if "const" in node else node.get("enum")
    if "type" not in node and isinstance(values, list) and values:
        # msgspec writes a Literal as its enum without the type, which Foxglove needs.
        node["type"] = _json_type(values, where)
    if "additionalProperties" in node and "properties" not in node:
        raise SchemaFormError(f"{where}: a map (use a list of objects or a model with a field per key)")
    if "prefixItems" in node:
        raise SchemaFormError(f"{where}: a tuple (use an object with named fields)")
    if isinstance(properties := node.get("properties"), Mapping):
        node["properties"] = {name: _foxglove_form(field, definitions, f"{where}.{name}")
                              for name, field in properties.items()}
    if isinstance(items := node.get("items"), Mapping):
        node["items"] = _foxglove_form(items, definitions, f"{where}[]")
    return node


def _json_type(values: list[object], where: str) -> str:
    kinds = {"string" if isinstance(v, str) else "boolean" if isinstance(v, bool) else "integer"
             if isinstance(v, int) else "number" if isinstance(v, float) else "other" for v in values}
    if len(kinds) != 1 or "other" in kinds:
        raise SchemaFormError(f"{where}: constants of mixed or unknown types {values}")
    return kinds.pop()


def schema_of(model: type[msgspec.Struct]) -> dict[str, object]:
    """The JSON Schema of ``model`` as Foxglove reads it; :class:`SchemaFormError` when it cannot be."""
    generated = msgspec.json.schema(model)
    definitions = generated.pop("$defs", {})
    schema = {"$schema": SCHEMA_DIALECT, **_foxglove_form(generated, definitions, model.__name__)}
    problems = schema_problems(schema)
    if problems:
        raise SchemaFormError(f"{model.__name__}: {'; '.join(problems)}")
    return schema


def schema_bytes(model: type[msgspec.Struct]) -> bytes:
    return json.dumps(schema_of(model), sort_keys=True).encode()


def schema_files() -> dict[str, str]:
    """File name -> content of every schema file, deterministic so staleness is a text comparison."""
    return {
        f"{name}.schema.json": json.dumps(schema_of(model), indent=2, sort_keys=True) + "\n"
        for name, model in MODELS.items()
    }


def write_schemas(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in schema_files().items():
        path = directory / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory", nargs="?", type=Path, default=SCHEMA_DIR)
    for path in write_schemas(parser.parse_args().directory):
        print(path)


if __name__ == "__main__":
    main()
