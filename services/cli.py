"""The ``vmci`` command: one sub-command per module, imported only when used.

Each command module exposes ``add_arguments(parser)`` and ``main(args) -> int``
(and may set ``LOG_LEVEL``, its default ``--log-level``). Importing lazily
keeps each command's start-up to the modules it uses. Every command follows
the same conventions: errors go to stderr as ``vmci COMMAND: what went
wrong``; exit 2 for bad usage or bad input, 1 for a failure while running;
``--log-level`` and one log format for all of them.

``--log-level`` and ``--log-level-all`` go before the command (``vmci --log-level debug evaluate ...``) or after
it; after it wins. ``--log-level`` sets vmci's own loggers (:data:`OWN_LOGGERS`); every other library's
(matplotlib's font search, PIL, asyncio, ...) stays at WARNING unless ``--log-level-all`` sets them all.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from vmci_services.transport.session_errors import SessionStartError
from vmci_stream.errors import InputError, MissingExtraError

COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("vmci_services.commands.simulate", "write labelled synthetic demonstrations (QTM TSV + label JSON)"),
    "evaluate": ("vmci_services.commands.evaluate", "segment demonstrations and score them with the paper protocol"),
    "gallery": ("vmci_services.commands.gallery", "a gallery of labelled building blocks, for naming segments"),
    "bench": ("vmci_services.commands.bench", "per-sample time and state memory of the online segmenter"),
    "import": ("vmci_services.commands.import_take", "convert a QTM TSV or C3D take + label JSON into an MCAP recording"),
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
OWN_LOGGERS = ("vmci", "qtm_rt")
"""The loggers ``--log-level`` sets: the programs' (``vmci.serve``, ``vmci.replay``, ...) and qtm-rt's, the QTM
protocol library through which the Qualisys bridge reports its connection. Every other logger has
``--log-level-all``'s level (default warning): ``vmci demo --log-level debug`` once printed 220 lines of
matplotlib's font search."""
log = logging.getLogger("vmci.cli")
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


def add_log_arguments(parser: argparse.ArgumentParser, default: str | None) -> None:
    """``--log-level`` (vmci's loggers) and ``--log-level-all`` (every logger), before or after the command."""
    shown = f" (default: {default})" if default else ""
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=None,
                        help=f"least severe log messages of vmci's own loggers shown on stderr{shown}")
    parser.add_argument("--log-level-all", choices=LOG_LEVELS, default=None,
                        help="the same for every logger, third-party libraries' (matplotlib, PIL, asyncio, ...) too, "
                             "and vmci's own unless --log-level is given (default: warning, or --log-level's if "
                             "that is less verbose)")


def configure_logging(own: str, everything: str | None = None) -> None:
    """One format on stderr; vmci's loggers at ``own``, all others at ``everything`` (None: warning, or ``own``
    where that is less verbose: ``--log-level error`` quiets the libraries' warnings too). As
    ``logging.basicConfig``, nothing where the process has configured logging already (``main()`` called from a
    program or a test): the loggers' levels are that program's to set."""
    if logging.getLogger().handlers:
        return
    own_level = logging.getLevelName(own.upper())
    logging.basicConfig(level=max(own_level, logging.WARNING) if everything is None else everything.upper(),
                        format=LOG_FORMAT, stream=sys.stderr)
    for name in OWN_LOGGERS:
        logging.getLogger(name).setLevel(own_level)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmci", description=DESCRIPTION, epilog=EPILOG, allow_abbrev=False)
    parser.add_argument("--version", action=_Version)
    add_log_arguments(parser, None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _command_at(argv: list[str]) -> int:
    """Where the command's name is: after the global options (``--log-level LEVEL``, ``--log-level=LEVEL``)."""
    at = 0
    while at < len(argv) and argv[at].startswith("-"):
        at += 2 if argv[at] in ("--log-level", "--log-level-all") else 1
    return at


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        build_parser().print_help(sys.stderr)
        return 2
    at = _command_at(argv)
    if at >= len(argv) or argv[at] not in COMMANDS:
        build_parser().parse_args(argv)  # --help and --version exit 0; a bad option or command is a usage error, 2
        build_parser().print_help(sys.stderr)  # options and no command
        return 2
    name = argv[at]
    # A bad level exits 2, as after the command; with no option before it, no parser is built (start-up).
    before = build_parser().parse_args(argv[:at]) if at else argparse.Namespace(log_level=None, log_level_all=None)
    if name in WITHOUT_PYTHON_SSL:
        sys.modules.setdefault("ssl", None)  # type: ignore[arg-type]
    try:
        module = importlib.import_module(COMMANDS[name][0])
    except MissingExtraError as error:  # an extra the command needs (plots, baselines) is not installed
        print(f"vmci {name}: {error}", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog=f"vmci {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    default = getattr(module, "LOG_LEVEL", "info")
    add_log_arguments(parser, default)
    args = parser.parse_args(argv[at + 1:])
    everything = args.log_level_all or before.log_level_all
    configure_logging(args.log_level or before.log_level or everything or default, everything)
    log.debug("vmci %s %s", name, " ".join(argv[at + 1:]))
    try:
        return int(module.main(args) or 0)
    except SessionStartError as error:
        print(f"vmci {name}: {error}", file=sys.stderr)
        return error.exit_code
    except (InputError, MissingExtraError) as error:  # what a command did not catch itself gets the conventions
        print(f"vmci {name}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
