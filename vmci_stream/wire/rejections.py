"""Why a payload on a vmci key is rejected: the kinds ``vmci serve`` counts in its metrics."""

from __future__ import annotations

PAYLOAD_ERROR_KINDS: dict[str, str] = {
    "wrong_type": "not a vmci message: unknown magic, not JSON, or JSON of another kind",
    "wrong_size": "binary frame whose length does not match its header",
    "malformed": "decodable bytes with invalid content (bad UTF-8, field out of range, invalid JSON fields)",
    "non_finite": "a coordinate is +-inf, or a marker is only partly NaN (occlusion is all three NaN)",
    "missing_marker": "the frame lacks the hand marker the segmenter is configured for",
    "rig_mismatch": "the frame's rig differs from the rig in its key expression",
    "time_backwards": "frame time not after the previous frame's time of the same rig",
    "time_jump": "frame time further ahead of the previous frame's than the wall time between their arrivals "
                 "plus max_time_jump_s (a forged far-future frame must not make the real ones look old)",
    "ahead_of_wall_clock": "the rig's stream time would run further ahead of the wall clock than the configuration's "
                           "max_lead_s (every 1/20 s of stream time is an engine step): a recording replayed faster "
                           "than real time needs its rig in unpaced_rigs",
    "rejected_by_engine": "the segmenter refused the sample (its message says why)",
    "segmenter_failed": "the segmenter raised an unexpected error on the payload (a defect, logged with its traceback "
                        "once per rig): the rig's stream restarts with fresh state",
}
"""Every ``PayloadError.kind`` and ``vmci serve`` rejection kind, with what it means."""

SERVICE_REFUSAL_KINDS: dict[str, str] = {
    "not_literal_rig": "the key's rig chunk is a wildcard or holds a reserved character (* $ ? # @): no rig is "
                       "created for it and nothing is published under it",
    "too_many_rigs": "a new rig beyond the configuration's max_rigs live rigs",
    "admission_limited": "a new rig beyond the configuration's new_rigs_per_s: rigs are taken on at a bounded rate "
                         "so that a flood of names cannot starve the running ones; its later frames are taken",
    "too_large": "a payload on a frames key over MAX_PAYLOAD_BYTES (128 KiB; a source's frames never are): refused by "
                 "its length alone, before it is copied out of Zenoh, so that a flood of big payloads cannot outrun the "
                 "service and pile up in its queue",
    "newcomer_queue_full": "a payload of a rig not taken on yet, dropped (oldest first) from the queue such payloads "
                           "share when the service's queues were full and it held the most: a flood of new names "
                           "costs the running rigs, each with a queue of its own, nothing",
}
"""What ``vmci serve`` refuses before any rig's state is touched (``metrics.service_refused``)."""


class PayloadError(ValueError):
    """A payload on a vmci key that cannot be decoded into its message; ``kind`` names the problem."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind

