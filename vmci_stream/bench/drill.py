"""What ``vmci drill`` measures: a good rig streaming in real time while an attacker on the same network
throws everything of issue 15 at the service; the report and its verdict (the issue's limits)."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

DRILL_RIG = "good"
FLOOD_RIGS = 10_000
HUGE_PAYLOAD_BYTES = 100 * 2**20
BIG_PAYLOAD_BYTES = 10**6
"""Each payload of the big-payload flood: under Zenoh's 16 MiB message limit, over ``MAX_PAYLOAD_BYTES``."""
BIG_FLOOD_S = 2.0
"""How long the attacker sends big payloads, as fast as its session takes them."""
BIG_FLOOD_RIG = "bulk"
NESTING = 20_000
"""Deep enough that a recursive parser fails (Python's recursion limit is 1000), small enough (120 kB) to reach
the JSON check: a payload over ``MAX_PAYLOAD_BYTES`` is refused by its length before it is read."""
WILDCARD_RIGS = ("*", "**", "a$*", "$*b")
"""Rig chunks Zenoh accepts in a put's key that are not one literal rig name (``?`` and ``#`` it refuses itself)."""

MAX_REFUSED_GOOD_S = 1.0
MAX_RSS_GROWTH_BYTES = 64 * 2**20
MAX_CPU_AFTER = 0.10
CPU_AFTER_S = 10.0
"""The service's CPU is measured this long after the flood ended (over ``CPU_WINDOW_S``)."""
CPU_WINDOW_S = 2.0


class _GoodRigReport(msgspec.Struct, frozen=True, kw_only=True):
    """What both drills report of the good rig and of the service."""

    good_rig: str
    stream_s: Annotated[float, Meta(description="stream time of the good rig, published in real time")]
    rate_hz: float
    frames: Annotated[int, Meta(description="good frames published")]
    frames_accepted: int
    good_dropped: int
    rss_before_bytes: int
    rss_after_bytes: int
    rss_peak_bytes: Annotated[int, Meta(description="the service's largest RSS seen during the attack")]
    cpu_before_attack: Annotated[float, Meta(description=(
        f"service CPU, fraction of a core, over the good rig's stream alone ({CPU_WINDOW_S:g} s before the attack)"))]
    cpu_after_flood: Annotated[float, Meta(description=(
        f"service CPU, fraction of a core, {CPU_AFTER_S:g} s after the flood"))]
    events: int
    events_offline: int
    change_points_match_offline: bool
    comparison: str
    wall_s: float


class DrillReport(_GoodRigReport, frozen=True, kw_only=True):
    """What ``vmci drill --json`` prints."""

    good_rejected: Annotated[dict[str, int], Meta(description=(
        "payloads refused on the good rig's key, by kind (the attacker's forged and nested ones among them)"))]
    good_frames_refused: Annotated[int, Meta(description="good frames refused after the forged far-future frame")]
    good_refused_s: Annotated[float, Meta(description="the same in stream seconds")]
    foreign_messages_on_good_keys: Annotated[int, Meta(description=(
        "messages of other rigs received on the good rig's segments and metrics keys"))]
    service_refused: Annotated[dict[str, int], Meta(description=(
        "what the service refused before any rig (its metrics)"))]
    live_rigs_at_end: int
    jump_rig_dropped: Annotated[int, Meta(description="metrics.dropped of a rig sent one frame numbered 2**32 - 1")]
    flood_rigs: int
    flood_s: Annotated[float, Meta(description="wall time to publish the flood of fresh rig names")]
    rss_growth_bytes: int
    big_flood_payloads: Annotated[int, Meta(description=(
        f"payloads of {BIG_PAYLOAD_BYTES} bytes sent on {BIG_FLOOD_RIG}'s frames key for {BIG_FLOOD_S:g} s"))]
    big_flood_refused: Annotated[int, Meta(description="of them, refused as too_large by the service")]

    @property
    def cpu_added_by_flood(self) -> float:
        """What the flood left the service busy with, over its cost for the good rig alone (the service polls
        its queue every millisecond while frames flow, ~0.1 of a core here whatever the rigs)."""
        return self.cpu_after_flood - self.cpu_before_attack

    @property
    def failed_checks(self) -> list[str]:
        """The limits the run broke, by name (none: the drill passed)."""
        checks = {
            "foreign_messages_on_good_keys": self.foreign_messages_on_good_keys == 0,
            "good_refused_s": self.good_refused_s < MAX_REFUSED_GOOD_S,
            "rss_growth_bytes": self.rss_growth_bytes < MAX_RSS_GROWTH_BYTES,
            "rss_peak_bytes": self.rss_peak_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_BYTES,
            "cpu_added_by_flood": self.cpu_added_by_flood < MAX_CPU_AFTER,
            "change_points_match_offline": self.change_points_match_offline,
            "jump_rig_dropped": self.jump_rig_dropped == 0,
        }
        return [name for name, ok in checks.items() if not ok]

    @property
    def passed(self) -> bool:
        return not self.failed_checks


def nested_json(levels: int = NESTING) -> bytes:
    """``{"a":`` nested ``levels`` deep: what made the parser recurse until RecursionError."""
    return b'{"a":' * levels + b"0" + b"}" * levels


FLOOD_RIG = "flooder"
FLOOD_FRAMES_PER_PAYLOAD = 64
"""As many frames as one payload may hold (``MAX_FRAMES_PER_PAYLOAD``), each a step of the engine at 20 Hz."""
FLOOD_RATE_HZ = 20.0
"""The flooder's claimed rate: the segmentation rate, so that every frame it sends is an engine step."""
MAX_GOOD_LATENCY_P99_MS = 50.0
MAX_CPU_AFTER_RIG_FLOOD = 0.10


class RigFloodReport(_GoodRigReport, frozen=True, kw_only=True):
    """What ``vmci drill --attack rig-flood --json`` prints: a good rig in real time beside a rig with valid
    credentials that sends as many engine steps as it can."""

    flood_rig: str
    flood_s: Annotated[float, Meta(description="how long the flooder published, as fast as its session took it")]
    flood_payloads: Annotated[int, Meta(description=(
        f"payloads of {FLOOD_FRAMES_PER_PAYLOAD} frames at a claimed {FLOOD_RATE_HZ:g} Hz, consecutive in number and "
        "time"))]
    flood_frames_in: Annotated[int, Meta(description="of their frames, those the service took in")]
    flood_frames_accepted: Annotated[int, Meta(description="of those, segmented (engine steps)")]
    flood_rejected: Annotated[dict[str, int], Meta(description="the flooder's refused frames, by kind")]
    flood_queue_dropped: Annotated[int, Meta(description="payloads dropped from the flooder's own full queue")]
    good_latency_ms_during_flood: Annotated[list[float], Meta(description=(
        "p50, p99 and max of frame put to event arrival, for the good rig's events triggered while the flood ran"))]
    good_events_during_flood: int
    good_latency_ms_p99: Annotated[float, Meta(description="p99 of frame put to event arrival over the whole stream")]

    @property
    def failed_checks(self) -> list[str]:
        """The limits the run broke, by name (none: the drill passed)."""
        during = self.good_latency_ms_during_flood
        checks = {
            "change_points_match_offline": self.change_points_match_offline,
            "good_events_during_flood": self.good_events_during_flood > 0,
            "good_latency_ms_during_flood": bool(during) and during[1] <= MAX_GOOD_LATENCY_P99_MS,
            "cpu_after_flood": self.cpu_after_flood < MAX_CPU_AFTER_RIG_FLOOD,
            "good_dropped": self.good_dropped == 0,
            "rss_peak_bytes": self.rss_peak_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_BYTES,
        }
        return [name for name, ok in checks.items() if not ok]

    @property
    def passed(self) -> bool:
        return not self.failed_checks


JUNK_RIG = "junk"


class JunkFloodReport(RigFloodReport, frozen=True, kw_only=True):
    """What ``vmci drill --attack junk-flood --json`` prints: a good rig in real time beside 1-byte payloads on
    another rig's frames key, as fast as they go (the ``flood_*`` fields are the junk's; each is ``wrong_type``).
    Every good frame is segmented or, if Zenoh's ring or the rig's queue dropped it, counted in
    ``good_dropped``."""

    service_refused: Annotated[dict[str, int], Meta(description=(
        "what the service refused before any rig, by kind (the good rig's last metrics)"))]

    @property
    def good_frames_uncounted(self) -> int:
        """Good frames neither segmented nor counted as dropped."""
        return self.frames - self.frames_accepted - self.good_dropped

    @property
    def failed_checks(self) -> list[str]:
        during = self.good_latency_ms_during_flood
        checks = {
            "good_dropped": self.good_dropped == 0,
            "good_frames_uncounted": self.good_frames_uncounted == 0,
            "change_points_match_offline": self.change_points_match_offline,
            "good_latency_ms_during_flood": bool(during) and during[1] <= MAX_GOOD_LATENCY_P99_MS,
            "cpu_after_flood": self.cpu_after_flood < MAX_CPU_AFTER_RIG_FLOOD,
            "rss_peak_bytes": self.rss_peak_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_BYTES,
        }
        return [name for name, ok in checks.items() if not ok]

    def summary_line(self) -> str:
        return (f"{self.flood_payloads} 1-byte payloads on {self.flood_rig}'s frames key in {self.flood_s:.1f} s "
                f"({self.flood_frames_in} taken in, refused {self.flood_rejected}, {self.flood_queue_dropped} dropped "
                f"from its queue); {self.good_rig}: {self.frames_accepted} of {self.frames} frames segmented, "
                f"{self.good_dropped} dropped, event latency p99 during the flood "
                f"{self.good_latency_ms_during_flood[1] if self.good_latency_ms_during_flood else '-'} ms; CPU "
                f"{self.cpu_after_flood:.1%} of a core {CPU_AFTER_S:g} s after")


JOIN_TIMEOUT_S = 10.0
"""How long ``vmci drill --idle-connections`` gives each new session to join: its frames segmented by the
service and its end of stream back (a reconnecting bridge retries for longer, but a lock-out lasts as long
as the attack)."""


class IdleConnectionsReport(msgspec.Struct, frozen=True, kw_only=True):
    """What ``vmci drill --idle-connections N --json`` prints."""

    idle_connections: Annotated[int, Meta(description=(
        "plain TCP connections to the service's listen endpoint that never send a byte, reopened as it drops them"))]
    sessions: Annotated[int, Meta(description="new Zenoh sessions that try to join, without the attack and then under it")]
    join_timeout_s: float
    joined_without_attack: Annotated[int, Meta(description=(
        "new sessions whose frames the service segmented and whose end of stream came back"))]
    joined_under_attack: Annotated[int, Meta(description="the same, while the idle connections were open")]
    idle_connections_reopened: Annotated[int, Meta(description=(
        "idle connections the service dropped during the attack (each reopened at once)"))]
    service_open_files_limit: Annotated[int, Meta(description=(
        "the service's soft limit of open files: past it, it cannot accept a connection"))]
    rss_before_attack_bytes: Annotated[int, Meta(description="the service's RSS after the sessions without the attack")]
    rss_under_attack_bytes: Annotated[int, Meta(description=(
        "its RSS after the sessions under the attack, the idle connections still open"))]
    wall_s: float

    @property
    def passed(self) -> bool:
        return self.joined_without_attack == self.joined_under_attack == self.sessions


EVALUATOR_ATTACKS: dict[str, str] = {
    "evaluator-junk-rigs": "junk payloads on the frames key of a fresh rig name each time",
    "evaluator-forged-streams": "segment events on one rig's segments key, each of a new (run_id, epoch)",
    "evaluator-zero-rate": "frames claiming rate_hz=0 on one rig, 64 a payload, 2 ms apart in stream time",
}
"""The floods of the live evaluator (``vmci drill --attack NAME``), by name."""
EVALUATOR_FLOOD_PAYLOADS: dict[str, int] = {
    "evaluator-junk-rigs": 400_000, "evaluator-forged-streams": 600_000, "evaluator-zero-rate": 100_000}
"""Each flood's payloads by default: 600k forged events and 6.4M frames as in issue 23; the junk on fresh names
as many as this machine's sender puts in about 10 s."""
GOOD_EVENTS = 6
"""Final events of the good rig's labelled stream, before and after the flood."""
MAX_RSS_GROWTH_EVALUATOR_BYTES = 64 * 2**20
MAX_CPU_AFTER_EVALUATOR = 0.10


class EvaluatorFloodReport(msgspec.Struct, frozen=True, kw_only=True):
    """What ``vmci drill --attack evaluator-* --json`` prints: the live evaluator (``vmci evaluate --live``) scores
    a good rig's stream, then is flooded, then scores the good rig's next stream."""

    attack: str
    what: str
    payloads: Annotated[int, Meta(description="payloads the flood put, as fast as its session took them")]
    frames: Annotated[int, Meta(description="frames in those payloads (0 for events or junk)")]
    flood_s: Annotated[float, Meta(description="wall time of the flood")]
    rss_before_bytes: Annotated[int, Meta(description="the evaluator's RSS before the flood (after one stream scored)")]
    rss_peak_bytes: Annotated[int, Meta(description="its largest RSS seen from the flood's start to the end")]
    rss_after_bytes: Annotated[int, Meta(description="its RSS once the good rig's stream after the flood is scored")]
    cpu_after_flood: Annotated[float, Meta(description=(
        f"its CPU, fraction of a core, over {CPU_WINDOW_S:g} s from {CPU_AFTER_S:g} s after the flood's end"))]
    good_scored_after_flood: Annotated[bool, Meta(description=(
        "the good rig's stream after the flood was scored, with every one of its events"))]
    good_events: Annotated[int, Meta(description=f"events in that report (of {GOOD_EVENTS})")]
    flood_report_dropped: Annotated[dict[str, int], Meta(description=(
        "the dropped counts of the report of the flooding rig's stream, ended after the flood (none for junk)"))]
    dropped: Annotated[dict[str, int], Meta(description=(
        "what the evaluator refused or dropped for all rigs, from the summary it printed at its exit"))]
    exit_code: Annotated[int, Meta(description="the evaluator's exit status after SIGTERM")]
    wall_s: float

    @property
    def failed_checks(self) -> list[str]:
        """The limits the run broke, by name (none: the drill passed)."""
        checks = {
            "rss_peak_bytes": self.rss_peak_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_EVALUATOR_BYTES,
            "rss_after_bytes": self.rss_after_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_EVALUATOR_BYTES,
            "cpu_after_flood": self.cpu_after_flood < MAX_CPU_AFTER_EVALUATOR,
            "good_scored_after_flood": self.good_scored_after_flood,
            "exit_code": self.exit_code == 0,
        }
        return [name for name, ok in checks.items() if not ok]

    @property
    def passed(self) -> bool:
        return not self.failed_checks

    def summary_line(self) -> str:
        return (f"{self.payloads} payloads of {self.what} in {self.flood_s:.1f} s; the evaluator's RSS "
                f"{self.rss_before_bytes / 2**20:.0f} MiB before, {self.rss_peak_bytes / 2**20:.0f} at most, "
                f"{self.rss_after_bytes / 2**20:.0f} after; CPU {self.cpu_after_flood:.1%} of a core {CPU_AFTER_S:g} s "
                f"after; the good rig scored after it: {self.good_scored_after_flood}; dropped {self.dropped}")


VIEW_FLOOD_RIGS = 20_000
"""Fresh rig names ``vmci drill --attack view-flood`` sends ``vmci view`` (issue 23: 20,000 in 0.8 s)."""
VIEW_EXIT_S = 15.0
"""How soon ``vmci view`` must exit after SIGTERM in the view flood (issue 23: it had not within 15 s)."""
MAX_RSS_GROWTH_VIEW_BYTES = 64 * 2**20


class ViewFloodReport(msgspec.Struct, frozen=True, kw_only=True):
    """What ``vmci drill --attack view-flood --json`` prints: ``vmci view``, watched by a WebSocket client, shows a
    good rig, is fed fresh rig names as fast as they go, and is sent SIGTERM as the flood ends."""

    rigs_sent: Annotated[int, Meta(description="fresh rig names, each a payload of two frames")]
    flood_s: float
    max_rigs: Annotated[int, Meta(description="the view's cap of rigs shown at once (its default)")]
    rigs_shown: Annotated[int, Meta(description="rigs whose hand speed the client received")]
    good_rig_shown_after_flood: Annotated[bool, Meta(description=(
        "the good rig's frame sent after the flood reached the client"))]
    channels_advertised: Annotated[int, Meta(description="channels the client was advertised, repeats counted")]
    channels: Annotated[int, Meta(description="the view's channels (one per kind, for every rig)")]
    advertisements: Annotated[int, Meta(description="advertise messages the client received")]
    advertisement_bytes: Annotated[int, Meta(description="their bytes, all together")]
    messages_received: Annotated[int, Meta(description="messages the client received on every channel")]
    rss_before_bytes: int
    rss_peak_bytes: Annotated[int, Meta(description="the view's largest RSS seen during the flood")]
    rss_at_sigterm_bytes: int
    exit_code: Annotated[int, Meta(description="the view's exit status after SIGTERM (-9: killed after 60 s)")]
    exit_s: Annotated[float, Meta(description="seconds from SIGTERM to its exit")]
    traceback: Annotated[bool, Meta(description="a traceback in its stderr")]
    wall_s: float

    @property
    def failed_checks(self) -> list[str]:
        checks = {
            "rigs_shown": self.rigs_shown <= self.max_rigs,
            "good_rig_shown_after_flood": self.good_rig_shown_after_flood,
            "advertisements": self.advertisements == 1 and self.channels_advertised == self.channels,
            "rss_peak_bytes": self.rss_peak_bytes - self.rss_before_bytes < MAX_RSS_GROWTH_VIEW_BYTES,
            "exit_code": self.exit_code == 0 and not self.traceback,
            "exit_s": self.exit_s < VIEW_EXIT_S,
        }
        return [name for name, ok in checks.items() if not ok]

    @property
    def passed(self) -> bool:
        return not self.failed_checks

    def summary_line(self) -> str:
        return (f"{self.rigs_sent} fresh rig names in {self.flood_s:.1f} s; {self.rigs_shown} rigs shown (at most "
                f"{self.max_rigs}); {self.advertisements} advertisement of {self.channels_advertised} channels, "
                f"{self.advertisement_bytes} bytes, to the client; RSS {self.rss_before_bytes / 2**20:.0f} -> "
                f"{self.rss_peak_bytes / 2**20:.0f} MiB at most; exit {self.exit_code} {self.exit_s:.1f} s after "
                f"SIGTERM")


MAX_HOSTILE_RSS_BYTES = 256 * 2**20
"""What one hostile file may cost the command that reads it, at most (a small file must never cost gigabytes:
``vmci replay`` of a small recording peaks near 60 MB)."""
MAX_HOSTILE_CPU_S = 10.0
HOSTILE_TIMEOUT_S = 60.0
"""Each command's limit: a FIFO that the old readers opened blocked them for ever."""


class HostileFileResult(msgspec.Struct, frozen=True, kw_only=True):
    """One hostile file through the ``vmci`` command that reads it, as a subprocess."""

    case: Annotated[str, Meta(description="the file, in words")]
    file_bytes: Annotated[int, Meta(description="its size on disk (-1: not a regular file)")]
    command: Annotated[str, Meta(description="the vmci command line, with the file's name alone")]
    exit_code: Annotated[int, Meta(description="its exit status (-9: killed at the time limit)")]
    expected_exit: int
    stderr_lines: int
    first_stderr_line: str
    says: Annotated[str, Meta(description="what its one line must say")]
    peak_rss_bytes: Annotated[int, Meta(description="the command's largest RSS (VmHWM, read every 2 ms)")]
    cpu_s: Annotated[float, Meta(description="its user + system CPU seconds")]
    wall_s: float

    @property
    def passed(self) -> bool:
        one_line = self.expected_exit == 0 or (self.stderr_lines == 1 and self.says in self.first_stderr_line)
        return (self.exit_code == self.expected_exit and one_line and "Traceback" not in self.first_stderr_line
                and self.peak_rss_bytes < MAX_HOSTILE_RSS_BYTES and self.cpu_s < MAX_HOSTILE_CPU_S)


class HostileFilesReport(msgspec.Struct, frozen=True, kw_only=True):
    """What ``vmci drill --attack hostile-files --json`` prints: files built to exhaust memory, hang or crash their
    reader (issue 23, item 5), each through the real command as a user runs it."""

    files: list[HostileFileResult]
    wall_s: float

    @property
    def failed_checks(self) -> list[str]:
        return [result.case for result in self.files if not result.passed]

    @property
    def passed(self) -> bool:
        return not self.failed_checks

    def summary_line(self) -> str:
        worst = max(self.files, key=lambda result: result.peak_rss_bytes)
        return (f"{len(self.files)} hostile files, {len(self.files) - len(self.failed_checks)} refused as they must "
                f"be; the most memory any cost: {worst.peak_rss_bytes / 2**20:.0f} MiB ({worst.case}), the most CPU "
                f"{max(result.cpu_s for result in self.files):.1f} s")
