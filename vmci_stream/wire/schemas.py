"""JSON Schema files of the wire messages, generated from the pydantic models.

``python -m vmci_stream.wire.schemas [DIR]`` rewrites ``schemas/*.schema.json``;
``tests/test_messages.py`` fails when the files there are stale. MCAP
recordings embed the same schemas in their channels (Foxglove reads them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pydantic import BaseModel

from vmci_stream.wire.frames import MocapFrame
from vmci_stream.wire.messages import JSON_MESSAGES

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
REPO_SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"

MODELS: dict[str, type[BaseModel]] = {"frame": MocapFrame, **JSON_MESSAGES}
"""Schema name -> model; the frame's schema describes its JSON form (the one MCAP files store)."""


def schema_of(model: type[BaseModel]) -> dict[str, object]:
    return {"$schema": SCHEMA_DIALECT, **model.model_json_schema()}


def schema_bytes(model: type[BaseModel]) -> bytes:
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
    parser.add_argument("directory", nargs="?", type=Path, default=REPO_SCHEMAS)
    for path in write_schemas(parser.parse_args().directory):
        print(path)


if __name__ == "__main__":
    main()
