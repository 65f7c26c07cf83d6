"""Whether Foxglove reads a recording: every JSON channel's schema passes its JSON-schema parser's rules and every
message is what its schema says (no null, no stray field); every protobuf channel has one of Foxglove's well-known
schemas, exactly as foxglove-sdk ships it, and every message decodes with it (the protobuf package, as a reader
would). Used by every test that writes a recording."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import foxglove.messages
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message
from mcap.reader import make_reader
from mcap.records import Schema

from vmci_stream.wire.foxglove_rules import schema_problems, value_problems


def protobuf_class(schema: Schema) -> type[Message]:
    """The message class of a protobuf channel's schema (a FileDescriptorSet), built as a reader builds it."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _protobuf_problems(schema: Schema) -> list[str]:
    well_known = getattr(foxglove.messages, schema.name.removeprefix("foxglove."), None)
    if not schema.name.startswith("foxglove.") or well_known is None:
        return [f"{schema.name} is not one of Foxglove's well-known schemas"]
    if bytes(well_known.get_schema().data) != bytes(schema.data):
        return [f"{schema.name} differs from the schema foxglove-sdk ships"]
    return []


def foxglove_problems(path: Path, *, first_problems: int = 10) -> tuple[list[str], Counter[str]]:
    """The first ``first_problems`` reasons Foxglove would not show a channel of ``path``, and messages per topic."""
    problems: list[str] = []
    messages: Counter[str] = Counter()
    parsed: dict[int, dict[str, object]] = {}
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            messages[channel.topic] += 1
            if channel.message_encoding == "protobuf" and schema is not None and schema.encoding == "protobuf":
                if channel.id not in parsed:
                    problems += [f"{channel.topic}: {p}" for p in _protobuf_problems(schema)]
                    parsed[channel.id] = {"protobuf": protobuf_class(schema)}
                try:
                    parsed[channel.id]["protobuf"].FromString(message.data)  # type: ignore[attr-defined]
                except DecodeError as error:
                    problems.append(f"{channel.topic} message {messages[channel.topic]}: {error}")
                continue
            if channel.id not in parsed:
                if schema is None or schema.encoding != "jsonschema" or channel.message_encoding != "json":
                    problems.append(f"{channel.topic}: not a JSON channel with a jsonschema schema")
                    parsed[channel.id] = {}
                    continue
                parsed[channel.id] = json.loads(schema.data)
                problems += [f"{channel.topic} ({schema.name}): {p}" for p in schema_problems(parsed[channel.id])]
            if parsed[channel.id] and len(problems) < first_problems:
                problems += [f"{channel.topic} message {messages[channel.topic]}: {p}"
                             for p in value_problems(parsed[channel.id], json.loads(message.data))]
    return problems[:first_problems], messages


def assert_foxglove_reads(path: Path, topics: set[str] | None = None) -> None:
    """Every channel of ``path`` parses in Foxglove (and, given ``topics``, at least those carry messages)."""
    problems, messages = foxglove_problems(path)
    assert not problems, f"{path.name}: Foxglove would refuse: {problems}"
    assert messages, f"{path.name}: no messages"
    if topics is not None:
        assert topics <= set(messages), f"{path.name}: topics {sorted(messages)}, expected at least {sorted(topics)}"
