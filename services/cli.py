"""The ``vmci`` command: one sub-command per module, imported only when used.

Each command module exposes ``add_arguments(parser)`` and ``main(args) -> int``.
Importing lazily keeps each command's start-up to the modules it uses.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("vmci_services.commands.simulate", "write labelled synthetic demonstrations (QTM TSV + label JSON)"),
    "evaluate": ("vmci_services.commands.evaluate", "segment demonstrations and score them with the paper protocol"),
    "bench": ("vmci_services.commands.bench", "per-sample time and state memory of the online segmenter"),
    "import": ("vmci_services.commands.import_tsv", "convert a QTM TSV + label JSON into an MCAP recording"),
    "replay": ("vmci_services.replay", "publish a recording's frames and labels over Zenoh"),
    "serve": ("vmci_services.serve", "segmenter service: frames in, segment events and metrics out"),
    "record": ("vmci_services.record", "write what flows on the Zenoh keys into MCAP"),
    "demo": ("vmci_services.demo", "replayer + segmenter + evaluator over loopback Zenoh"),
    "router": ("vmci_services.router", "run a Zenoh router for multi-host set-ups"),
    "qualisys": ("vmci_services.qualisys", "bridge a Qualisys QTM real-time stream onto Zenoh"),
    "qtm-emulator": ("vmci_services.qtm_emulator", "serve a recording over the QTM RT protocol"),
    "soak": ("vmci_services.soak", "hours of accelerated stream through the real service path"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmci", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"vmci {importlib.metadata.version('vmci-stream')}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv or ["--help"])
        return 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"vmci {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    return int(module.main(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
