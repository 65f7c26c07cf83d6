"""``vmci simulate``: write a labelled synthetic demonstration as QTM TSV + label JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vmci_stream.io.labels import change_point_frames, labels_path_for, write_labels
from vmci_stream.io.qtm_tsv import write_tsv
from vmci_stream.sim.simulate import REACH_LABEL, SimulationParams, simulate_demonstration


def add_arguments(parser: argparse.ArgumentParser) -> None:
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--seconds", type=float, help="length of the demonstration in seconds")
    length.add_argument("--reaches", type=int, help="number of reaches (default without --seconds: 8)")
    parser.add_argument("--rate", type=float, default=60.0, help="frame rate in Hz, at most 500 (default: 60)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--noise-mm", type=float, default=0.5, help="sensor noise standard deviation in mm (default: 0.5)")
    parser.add_argument("--occlusion-prob", type=float, default=0.0,
                        help="chance that a movement has an occlusion gap of the hand marker (default: 0)")
    parser.add_argument("--first-frame", type=int, default=1, help="QTM frame number of the first frame (default: 1)")
    parser.add_argument("-o", "--output", type=Path, required=True,
                        help="output TSV; the labels go beside it as <stem>_manually_segmented.json")


def main(args: argparse.Namespace) -> int:
    try:
        params = SimulationParams(
            rate_hz=args.rate, reaches=args.reaches, duration_s=args.seconds, first_frame=args.first_frame,
            noise_mm=args.noise_mm, occlusion_prob=args.occlusion_prob,
        )
    except ValueError as error:
        print(f"vmci simulate: error: {error}", file=sys.stderr)
        return 2
    recording, labels = simulate_demonstration(params, args.seed)
    labels_path = labels_path_for(args.output)
    try:
        write_tsv(args.output, recording, description=f"vmci simulate, seed {args.seed}")
        write_labels(labels_path, labels)
    except OSError as error:
        print(f"vmci simulate: error: cannot write {error.filename}: {error.strerror}", file=sys.stderr)
        return 2
    summary = {
        "path": str(args.output),
        "labels_path": str(labels_path),
        "rate_hz": params.rate_hz,
        "frames": len(recording.frame_numbers),
        "reaches": sum(segment.label == REACH_LABEL for segment in labels),
        "change_points": len(change_point_frames(labels)),
    }
    print(json.dumps(summary))
    return 0
