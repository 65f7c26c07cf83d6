"""Whether Foxglove reads a recording: every channel's schema passes its JSON-schema parser's rules, every message
is what its schema says (no null, no stray field). Used by every test that writes a recording."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader

from vmci_stream.wire.foxglove_rules import schema_problems, value_problems


def foxglove_problems(path: Path, *, first_problems: int = 10) -> tuple[list[str], Counter[str]]:
    """The first ``first_problems`` reasons Foxglove would not show a channel of ``path``, and messages per topic."""
    problems: list[str] = []
    messages: Counter[str] = Counter()
    parsed: dict[int, dict[str, object]] = {}
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            messages[channel.topic] += 1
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
