"""``vmci import TAKE -o TAKE.mcap``: a QTM TSV export or a C3D file, and its labels, as an MCAP recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from vmci_stream.errors import InputError
from vmci_stream.io import foxglove_channels
from vmci_stream.io.labels import labels_path_for, read_labels
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording, read_tsv
from vmci_stream.io.recording.writer import write_demonstration


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tsv", type=Path, metavar="TAKE",
                        help="QTM 3D TSV export, or a C3D file (.c3d: any vendor's; needs the c3d extra)")
    parser.add_argument("-o", "--output", type=Path, help="MCAP file to write (default: the take's name, .mcap)")
    parser.add_argument("--labels", type=Path,
                        help="label JSON (default: <stem>_manually_segmented.json beside the take, when it exists)")
    parser.add_argument("--no-labels", action="store_true", help="write no labels channel")
    parser.add_argument("--rig", default="rig1", help="rig name of the frames (Zenoh key vmci/<rig>/frames)")
    parser.add_argument("--demo", help="demonstration name (default: the take's stem)")
    parser.add_argument("--markers", nargs="+", metavar="NAME", help="markers to keep (default: all)")
    parser.add_argument("--hand-marker", metavar="NAME",
                        help=f"the marker that is the hand: Foxglove's hand speed and highlighted marker (default "
                             f"'{HAND_MARKER}', where the take has it); a name the take does not have is refused "
                             f"with the names it has")
    parser.add_argument("--json-only", action="store_true",
                        help="only the JSON channels, not Foxglove's 3D markers, hand speed and log (those are "
                             "written when the foxglove extra is installed)")
    parser.add_argument("--time-zone", default="UTC", metavar="ZONE",
                        help="time zone of the PC that ran QTM, e.g. Europe/Berlin: the TSV's TIME_STAMP is its "
                             "local time, and it sets the recording's wall-clock times (default: UTC; a C3D file "
                             "has no start time: its times count from the epoch)")


def read_take(path: Path) -> QtmRecording:
    """A TSV export or, by its suffix, a C3D file (the C3D reader is imported only for one)."""
    if path.suffix.lower() == ".c3d":
        from vmci_stream.io.c3d import read_c3d

        return read_c3d(path)
    return read_tsv(path)


def main(args: argparse.Namespace) -> int:
    output = args.output or args.tsv.with_suffix(".mcap")
    try:
        time_zone = ZoneInfo(args.time_zone)
    except (ZoneInfoNotFoundError, ValueError):
        print(f"vmci import: unknown time zone {args.time_zone!r} (an IANA name such as Europe/Berlin)",
              file=sys.stderr)
        return 2
    try:
        recording = read_take(args.tsv)
        labels = None
        if not args.no_labels:
            labels_path = args.labels or labels_path_for(args.tsv)
            if args.labels is not None or labels_path.is_file():
                labels = read_labels(labels_path)
        for name in [*(args.markers or []), *([args.hand_marker] if args.hand_marker else [])]:
            recording.marker(name)
        if args.hand_marker and args.markers is not None and args.hand_marker not in args.markers:
            raise InputError(f"the hand marker {args.hand_marker!r} is not among --markers {args.markers}")
        frames = write_demonstration(output, recording, labels, rig=args.rig, demo=args.demo or args.tsv.stem,
                                     markers=args.markers, time_zone=time_zone,
                                     hand_marker=args.hand_marker or HAND_MARKER,
                                     foxglove_channels=not args.json_only and foxglove_channels.available())
    except (InputError, KeyError) as error:
        # A KeyError's text is its argument quoted: the message alone reads as the others do.
        print(f"vmci import: {error.args[0] if isinstance(error, KeyError) else error}", file=sys.stderr)
        return 2
    print(f"{output}: {frames} frames at {recording.rate_hz:g} Hz, "
          f"{'no labels' if labels is None else f'{len(labels)} labelled segments'}")
    return 0
