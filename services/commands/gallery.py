"""``vmci gallery``: a gallery of labelled building blocks from demonstrations, for naming segments (1-NN)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vmci_stream.errors import InputError
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.labelling.distance import DISTANCES
from vmci_stream.labelling.examples import gallery_from_demos
from vmci_stream.labelling.features import DEFAULT_POINTS
from vmci_stream.labelling.gallery import write_gallery
from vmci_stream.params import DEFAULT_PARAMS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("demos", nargs="+", type=Path, metavar="DEMO.tsv",
                        help="QTM TSV exports; labels are read from <stem>_manually_segmented.json beside each")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="GALLERY.json")
    parser.add_argument("--per-class", type=int, default=1, metavar="K",
                        help="keep at most K examples per class, the first ones in the order given (default 1)")
    parser.add_argument("--distance", choices=DISTANCES, default="euclidean",
                        help="how segments are compared with the examples (default euclidean)")
    parser.add_argument("--points", type=int, default=DEFAULT_POINTS,
                        help=f"points of each resampled trajectory (default {DEFAULT_POINTS}: start and end)")
    parser.add_argument("--rate", type=float, default=DEFAULT_PARAMS.rate_hz, metavar="HZ",
                        help="segmentation rate (default %(default)g)")
    parser.add_argument("--hand-marker", default=HAND_MARKER, metavar="NAME",
                        help="the marker segmented as the hand (default '%(default)s'); a name the files do not "
                             "have is refused with the names they have")


def main(args: argparse.Namespace) -> int:
    try:
        gallery = gallery_from_demos(args.demos, per_class=args.per_class, distance=args.distance,
                                     points=args.points, hand_marker=args.hand_marker, rate_hz=args.rate)
        write_gallery(args.output, gallery)
    except (InputError, KeyError, ValueError, OSError) as error:
        # A KeyError's text is its argument quoted: the message alone reads as the others do.
        print(f"vmci gallery: {error.args[0] if isinstance(error, KeyError) else error}", file=sys.stderr)
        return 2
    counts = {name: sum(e.label == name for e in gallery.examples) for name in gallery.classes}
    print(f"wrote {args.output}: {len(gallery.examples)} examples of {len(counts)} classes "
          f"({', '.join(f'{n} {name}' for name, n in counts.items())}), unknown beyond "
          f"{gallery.threshold_mm:.0f} mm", file=sys.stderr)
    return 0
