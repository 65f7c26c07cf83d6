"""The ``vmci`` command: one sub-command per module, imported only when used.

Each command module exposes ``add_arguments(parser)`` and ``main(args) -> int``
(and may set ``LOG_LEVEL``, its default ``--log-level``). Importing lazily
keeps each command's start-up to the modules it uses. Every command follows
the same conventions: errors go to stderr as ``vmci COMMAND: what went
wrong``; exit 2 for bad usage or bad input, 1 for a failure while running;
``--log-level`` and one log format for all of them.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from vmci_services.transport.session_errors import SessionStartError
from vmci_stream.errors import InputError

COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("vmci_services.commands.simulate", "write labelled synthetic demonstrations (QTM TSV + label JSON)"),
    "evaluate": ("vmci_services.commands.evaluate", "segment demonstrations and score them with the paper protocol"),
    "gallery": ("vmci_services.commands.gallery", "a gallery of labelled building blocks, for naming segments"),
    "bench": ("vmci_services.commands.bench", "per-sample time and state memory of the online segmenter"),
    "import": ("vmci_services.commands.import_tsv", "convert a QTM TSV + label JSON into an MCAP recording"),
    "replay": ("vmci_services.programs.replay", "publish a recording's frames and labels over Zenoh"),
    "serve": ("vmci_services.programs.serve", "segmenter service: frames in, segment events and metrics out"),
    "record": ("vmci_services.programs.record", "write what flows on the Zenoh keys into MCAP"),
    "demo": ("vmci_services.programs.demo", "replayer + segmenter + evaluator over loopback Zenoh"),
    "router": ("vmci_services.programs.router", "run a Zenoh router for multi-host set-ups"),
    "qualisys": ("vmci_services.programs.qualisys", "bridge a Qualisys QTM real-time stream onto Zenoh"),
    "qtm-emulator": ("vmci_services.programs.qtm_emulator", "serve a recording over the QTM RT protocol"),
    "ros2-source": ("vmci_services.programs.ros2_source", "a ROS 2 topic of poses as a rig's frames (rmw_zenoh's way)"),
    "soak": ("vmci_services.harness.soak", "hours of accelerated stream through the real service path"),
    "drill": ("vmci_services.harness.drill", "a good rig in real time against a hostile network: what got through, what it cost"),
    "view": ("vmci_services.programs.view", "show the rigs live in Foxglove (a WebSocket server; the foxglove extra)"),
}

DESCRIPTION = (
    "Online, unsupervised segmentation of human manipulation movements (vMCI) beside a motion-capture rig: "
    "each goal-directed hand movement is cut out as it happens and published as a segment event over "
    "Eclipse Zenoh."
)
EPILOG = "Start with 'vmci demo'. 'vmci COMMAND --help' lists a command's options."
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
"""The one log format of every service (on stderr)."""
LOG_LEVELS = ("debug", "info", "warning", "error")
WITHOUT_PYTHON_SSL = frozenset({"serve"})
"""Commands that run beside a rig on small computers and open no TLS stream in Python (Zenoh's TLS is its
own, in Rust): asyncio imports Python's ssl module for streams they never open, 4.7 MB of RSS, so it is kept
out of them (``import ssl`` raises ImportError there, and asyncio runs without it)."""


class _Version(argparse.Action):
    """``--version``, looked up only when asked: ``importlib.metadata`` costs every command about 5 MB of RSS
    and 40 ms of start-up (the email and zipfile machinery it imports), ``vmci serve`` included."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS) -> None:
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0,
                         help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        import importlib.metadata

        print(f"vmci {importlib.metadata.version('vmci-stream')}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmci", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        build_parser().print_help(sys.stderr)
        return 2
    if argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # --help and --version exit 0; anything else is a usage error, exit 2
        return 2
    name = argv[0]
    if name in WITHOUT_PYTHON_SSL:
        sys.modules.setdefault("ssl", None)  # type: ignore[arg-type]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"vmci {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=getattr(module, "LOG_LEVEL", "info"),
                        help="least severe log messages shown on stderr (default: %(default)s)")
    args = parser.parse_args(argv[1:])
    logging.basicConfig(level=args.log_level.upper(), format=LOG_FORMAT, stream=sys.stderr)
    try:
        return int(module.main(args) or 0)
    except SessionStartError as error:
        print(f"vmci {name}: {error}", file=sys.stderr)
        return error.exit_code
    except InputError as error:  # bad input that a command did not catch itself still gets the conventions
        print(f"vmci {name}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
