"""Scores of the names given to building blocks: accuracy, macro F1, confusion (``vmci evaluate --gallery``).

Two questions, two sets of segments:

- the labelled segments themselves, cut where the labels say: how well the
  classifier names a building block;
- the detected segments, each between two consecutive final change points: each
  takes the class of the labelled span it overlaps most, and is not scored when it
  overlaps none, or mostly a span that is no building block (``idle``). This is
  what a controller listening to the stream gets.
"""

from __future__ import annotations

from collections.abc import Sequence

from vmci_stream.labelling.examples import LabelledSpan
from vmci_stream.labelling.gallery import UNKNOWN


def overlapped_class(start_index: int, end_index: int, spans: Sequence[LabelledSpan]) -> str | None:
    """The class of the span that overlaps samples ``start_index..end_index`` most (the earliest of equals);
    None when none overlaps or the most overlapping is no building block.

    Examples
    --------
    >>> spans = [LabelledSpan("reach", 0, 10), LabelledSpan("idle", 10, 30), LabelledSpan("lift", 30, 50)]
    >>> overlapped_class(5, 12, spans), overlapped_class(12, 29, spans), overlapped_class(60, 70, spans)
    ('reach', None, None)
    """
    best, best_overlap = None, 0
    for span in spans:
        overlap = min(end_index, span.end_index) - max(start_index, span.start_index)
        if overlap > best_overlap:
            best, best_overlap = span, overlap
    return best.label if best is not None and best.is_building_block else None


def confusion(pairs: Sequence[tuple[str, str]], classes: Sequence[str] = ()) -> dict[str, dict[str, int]]:
    """``{true class: {predicted class: count}}``; rows every class of ``classes`` and every true class,
    columns those, every predicted class and ``unknown``.

    Examples
    --------
    >>> confusion([("reach", "reach"), ("reach", "lift")])
    {'reach': {'lift': 1, 'reach': 1, 'unknown': 0}}
    """
    truths = sorted({*classes, *(t for t, _ in pairs)})
    predicted = [*sorted({*truths, *(p for _, p in pairs)} - {UNKNOWN}), UNKNOWN]
    table = {t: dict.fromkeys(predicted, 0) for t in truths}
    for truth, guess in pairs:
        table[truth][guess] += 1
    return table


def macro_f1_of(table: dict[str, dict[str, int]]) -> float:
    """Mean F1 over the classes that occur as truth in a confusion table (``unknown`` is a wrong name)."""
    scores = []
    for name, row in table.items():
        if not sum(row.values()):
            continue
        tp = row.get(name, 0)
        fn = sum(row.values()) - tp
        fp = sum(other.get(name, 0) for truth, other in table.items() if truth != name)
        scores.append(2 * tp / (2 * tp + fp + fn) if tp else 0.0)
    return sum(scores) / len(scores) if scores else 0.0


def macro_f1(pairs: Sequence[tuple[str, str]]) -> float:
    """Mean over the true classes of each class's F1 (``unknown`` counts as a wrong name).

    Examples
    --------
    >>> macro_f1([("reach", "reach"), ("reach", "lift"), ("lift", "lift")])
    0.6666666666666666
    """
    return macro_f1_of(confusion(pairs))


def accuracy_of(table: dict[str, dict[str, int]]) -> float | None:
    """Share of the table's segments named right (None when it is empty)."""
    total = sum(sum(row.values()) for row in table.values())
    return sum(row.get(name, 0) for name, row in table.items()) / total if total else None


def pooled_confusion(tables: Sequence[dict[str, dict[str, int]]]) -> dict[str, dict[str, int]]:
    """The confusion tables of several demonstrations added up."""
    rows = sorted({t for table in tables for t in table})
    columns = [*sorted({c for table in tables for row in table.values() for c in row} - {UNKNOWN}), UNKNOWN]
    pooled = {t: dict.fromkeys(columns, 0) for t in rows}
    for table in tables:
        for truth, row in table.items():
            for guess, count in row.items():
                pooled[truth][guess] += count
    return pooled


def accuracy(pairs: Sequence[tuple[str, str]]) -> float | None:
    return sum(t == p for t, p in pairs) / len(pairs) if pairs else None


def label_report(true_pairs: Sequence[tuple[str, str]], detected_pairs: Sequence[tuple[str, str]],
                 classes: Sequence[str]) -> dict[str, object]:
    """The ``labels`` entry of a report: accuracies on both sets; macro F1 and confusion on the detected
    segments (what the stream gives); the true segments' confusion beside it."""
    return {
        "accuracy_true_segments": accuracy(true_pairs),
        "accuracy_detected_segments": accuracy(detected_pairs),
        "macro_f1": macro_f1(detected_pairs),
        "confusion": confusion(detected_pairs, classes),
        "macro_f1_true_segments": macro_f1(true_pairs),
        "confusion_true_segments": confusion(true_pairs, classes),
        "true_segments": len(true_pairs),
        "detected_segments_scored": len(detected_pairs),
        "unknown_true_segments": sum(p == UNKNOWN for _, p in true_pairs),
        "unknown_detected_segments": sum(p == UNKNOWN for _, p in detected_pairs),
    }
