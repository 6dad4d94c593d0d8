"""The wire protocol of fgrl's multi-process runtime, mirrored with ctypes.

Every type here has the size, alignment and field offsets of its ``#[repr(C)]``
twin in ``runtime/ipc/src/protocol.rs`` and the same iceoryx2 type name
(``fgrl.*``, returned by the ``type_name()`` static method the iceoryx2 Python
bindings look for). iceoryx2 compares type name, size and alignment when a
port opens a service; on top of that every header carries
:data:`PROTOCOL_VERSION` and :data:`LAYOUT_FINGERPRINT`.

:data:`LAYOUT_FINGERPRINT` is *computed* here from the ctypes layouts, by the
same rule as the Rust constant (FNV-1a over the little-endian bytes of the
64-bit words ``[size, align, offset of each field…]`` of each type, each
type's hash rotated left by ``7 × its index`` and XORed), so a layout that
drifted from the Rust side gives another fingerprint, and the policy refuses
it in words. ``tests/test_protocol.py`` pins the value.
"""

from __future__ import annotations

import ctypes
from typing import List, Sequence, Tuple, Type

#: Version of the protocol (``PROTOCOL_VERSION`` in protocol.rs).
PROTOCOL_VERSION = 3
#: Most hierarchy levels a message can describe.
MAX_LEVELS = 8
#: Most environment slots one simulator process can host.
MAX_SLOTS = 64
#: ``JoinRequest.seat`` of a simulator that takes any free external seat.
ANY_SEAT = 0xFFFF_FFFF
#: Simulators that may wait on the ``join`` channel at once.
JOIN_PORTS = 80
#: Longest simulator name and morphology name in a JoinRequest, bytes.
NAME_LEN = 64
# Service settings, as runtime/src/ipc/protocol.rs `mod service` (docs/protocol.md,
# "Service settings"): whoever opens a service first creates it with these.
HISTORY_SIZE = 0
SUBSCRIBER_MAX_BUFFER_SIZE = 4
SUBSCRIBER_MAX_BORROWED_SAMPLES = 2
MIN_NODES = 20


def max_nodes(publishers: int, subscribers: int) -> int:
    """Nodes a service has room for: every port's and as many for dead ones, at least 20."""
    return max(2 * (publishers + subscribers), MIN_NODES)


#: Channel a simulator asks to join on (80 senders, 1 receiver).
JOIN_CHANNEL = "join"
#: Channel the policy answers on (1 sender, 80 receivers).
REPLY_CHANNEL = "join/reply"
#: How often a join request is repeated until answered, seconds.
JOIN_RESEND = 0.25
#: How long a blocked wait sleeps before it checks that its peers are alive, seconds.
LIVENESS_TICK = 0.25


class Phase:
    """What a parameter batch is for (``EpisodeTag.phase``)."""

    TRAIN = 0
    EVAL = 1
    SHUTDOWN = 2


class Flags:
    """Flags of a step or an episode (``SlotReport.flags``)."""

    TERMINATED = 1
    TRUNCATED = 2
    HAS_SUCCESS = 4
    HAS_NMI = 8


class SlotKind:
    """What a slot does on this step (``SlotCommand.kind`` / ``SlotReport.kind``)."""

    IDLE = 0
    RESET = 1
    STEP = 2


class Control:
    """What the whole simulator does (``ActHeader.control``)."""

    RUN = 0
    SHUTDOWN = 1


class JoinFlags:
    """Flags of a JoinRequest."""

    #: Started by ``fgrl launch``, which restarts it when it dies.
    MANAGED = 1


class JoinStatus:
    """Answers of a JoinReply."""

    ACCEPTED = 0
    REFUSED = 1


u8, u32, u64, f32, f64 = (
    ctypes.c_uint8,
    ctypes.c_uint32,
    ctypes.c_uint64,
    ctypes.c_float,
    ctypes.c_double,
)


def _named(name: str):
    def type_name() -> str:
        return name

    return staticmethod(type_name)


class ParamsHeader(ctypes.Structure):
    """trainer → policy (not used by simulators; part of the fingerprint)."""

    _fields_ = [
        ("version", u32),
        ("phase", u32),
        ("fingerprint", u64),
        ("generation", u64),
        ("run_seed", u64),
        ("sent_ns", u64),
        ("num_sets", u32),
        ("episodes_per_set", u32),
        ("common_seeds", u32),
        ("num_levels", u32),
        ("level_sizes", u32 * MAX_LEVELS),
        ("trainer_session", u64),
        ("lead_eval_episodes", u32),
        ("reserved", u32),
    ]
    type_name = _named("fgrl.ParamsHeader")


class EpisodeTag(ctypes.Structure):
    """Which episode a slot is running: echoed from command to report."""

    _fields_ = [
        ("generation", u64),
        ("phase", u32),
        ("set", u32),
        ("episode", u32),
        ("reserved", u32),
    ]
    type_name = _named("fgrl.EpisodeTag")


class SlotCommand(ctypes.Structure):
    """policy → simulator: what one slot does."""

    _fields_ = [
        ("kind", u32),
        ("reserved", u32),
        ("seed", u64),
        ("tag", EpisodeTag),
    ]
    type_name = _named("fgrl.SlotCommand")


class SlotReport(ctypes.Structure):
    """simulator → policy: what one slot did."""

    _fields_ = [
        ("kind", u32),
        ("flags", u32),
        ("reward", f32),
        ("success", f32),
        ("nmi", f32),
        ("reserved", u32),
        ("tag", EpisodeTag),
    ]
    type_name = _named("fgrl.SlotReport")


class ObsHeader(ctypes.Structure):
    """simulator → policy: header of one observation batch for all slots."""

    _fields_ = [
        ("version", u32),
        ("sim_id", u32),
        ("fingerprint", u64),
        ("step", u64),
        ("sim_sent_ns", u64),
        ("num_slots", u32),
        ("obs_len", u32),
        ("slots", SlotReport * MAX_SLOTS),
    ]
    type_name = _named("fgrl.ObsHeader")


class ActHeader(ctypes.Structure):
    """policy → simulator: header of one action batch for all slots."""

    _fields_ = [
        ("version", u32),
        ("sim_id", u32),
        ("fingerprint", u64),
        ("step", u64),
        ("obs_sent_ns", u64),
        ("policy_recv_ns", u64),
        ("policy_done_ns", u64),
        ("control", u32),
        ("action_len", u32),
        ("num_slots", u32),
        ("reserved", u32),
        ("slots", SlotCommand * MAX_SLOTS),
    ]
    type_name = _named("fgrl.ActHeader")


class ReturnsHeader(ctypes.Structure):
    """policy → trainer (not used by simulators; part of the fingerprint)."""

    _fields_ = [
        ("version", u32),
        ("phase", u32),
        ("fingerprint", u64),
        ("generation", u64),
        ("sent_ns", u64),
        ("num_levels", u32),
        ("num_episodes", u32),
        ("kind", u32),
        ("has_batch", u32),
        ("policy_session", u64),
        ("trainer_session", u64),
    ]
    type_name = _named("fgrl.ReturnsHeader")


class EpisodeReturn(ctypes.Structure):
    """policy → trainer (not used by simulators; part of the fingerprint)."""

    _fields_ = [
        ("tag", EpisodeTag),
        ("steps", u64),
        ("flags", u32),
        ("success", f32),
        ("nmi", f32),
        ("reserved", u32),
        ("returns", f64 * MAX_LEVELS),
    ]
    type_name = _named("fgrl.EpisodeReturn")


class JoinRequest(ctypes.Structure):
    """simulator → policy on ``join``: "I want to serve this run; this is my agent".

    The payload holds the agent's undirected edges as ``2 × num_edges`` u32
    node indices. Frozen layout: never changes between protocol versions.
    """

    _fields_ = [
        ("version", u32),
        ("flags", u32),
        ("fingerprint", u64),
        ("nonce", u64),
        ("pid", u32),
        ("seat", u32),
        ("num_slots", u32),
        ("num_nodes", u32),
        ("obs_dim", u32),
        ("action_dim", u32),
        ("feature_dim", u32),
        ("num_edges", u32),
        ("max_steps", u32),
        ("action_choices", u32),
        ("name", u8 * NAME_LEN),
        ("morphology", u8 * NAME_LEN),
    ]
    type_name = _named("fgrl.JoinRequest")


class JoinReply(ctypes.Structure):
    """policy → simulators on ``join/reply``: the answer to the request with the same nonce.

    The payload is a UTF-8 message (why a request was refused; empty when
    accepted). Frozen layout.
    """

    _fields_ = [
        ("version", u32),
        ("status", u32),
        ("fingerprint", u64),
        ("nonce", u64),
        ("session", u64),
        ("seat", u32),
        ("num_slots", u32),
        ("step_timeout_ms", u32),
        ("max_steps", u32),
    ]
    type_name = _named("fgrl.JoinReply")


#: Every payload type with the fields the fingerprint covers, in the order of
#: the ``layout!`` lines of protocol.rs (a moved field changes its offset there).
FINGERPRINT_LAYOUT: Sequence[Tuple[Type[ctypes.Structure], Tuple[str, ...]]] = (
    (ParamsHeader, ("version", "phase", "fingerprint", "generation", "run_seed", "sent_ns",
                    "num_sets", "episodes_per_set", "common_seeds", "num_levels",
                    "level_sizes", "trainer_session", "lead_eval_episodes", "reserved")),
    (EpisodeTag, ("generation", "phase", "set", "episode", "reserved")),
    (SlotCommand, ("kind", "reserved", "seed", "tag")),
    (SlotReport, ("kind", "flags", "reward", "success", "nmi", "reserved", "tag")),
    (ObsHeader, ("version", "sim_id", "fingerprint", "step", "sim_sent_ns", "num_slots",
                 "obs_len", "slots")),
    (ActHeader, ("version", "sim_id", "fingerprint", "step", "obs_sent_ns", "policy_recv_ns",
                 "policy_done_ns", "control", "action_len", "num_slots", "reserved", "slots")),
    (ReturnsHeader, ("version", "phase", "fingerprint", "generation", "sent_ns", "num_levels",
                     "num_episodes", "kind", "has_batch", "policy_session", "trainer_session")),
    (EpisodeReturn, ("tag", "steps", "flags", "success", "nmi", "reserved", "returns")),
    (JoinRequest, ("version", "flags", "fingerprint", "nonce", "pid", "seat", "num_slots",
                   "num_nodes", "obs_dim", "action_dim", "feature_dim", "num_edges",
                   "max_steps", "action_choices", "name", "morphology")),
    (JoinReply, ("version", "status", "fingerprint", "nonce", "session", "seat", "num_slots",
                 "step_timeout_ms", "max_steps")),
)
#: Every payload type.
FINGERPRINT_TYPES: Sequence[Type[ctypes.Structure]] = tuple(t for t, _ in FINGERPRINT_LAYOUT)

_MASK = (1 << 64) - 1


def fnv1a(words: Sequence[int]) -> int:
    """FNV-1a (64 bit) over the 8 little-endian bytes of each word."""
    h = 0xCBF2_9CE4_8422_2325
    for w in words:
        for b in int(w).to_bytes(8, "little"):
            h ^= b
            h = (h * 0x0100_0000_01B3) & _MASK
    return h


def _rotl(x: int, n: int) -> int:
    n %= 64
    return ((x << n) | (x >> (64 - n))) & _MASK if n else x


def layout_words(t: Type[ctypes.Structure], fields: Sequence[str]) -> List[int]:
    """``[size, align, offset of each named field…]`` of a ctypes structure."""
    return [ctypes.sizeof(t), ctypes.alignment(t)] + [getattr(t, f).offset for f in fields]


def layout_fingerprint(
    version: int = PROTOCOL_VERSION,
    layout: Sequence[Tuple[Type[ctypes.Structure], Sequence[str]]] = FINGERPRINT_LAYOUT,
) -> int:
    """The rule of ``LAYOUT_FINGERPRINT`` in protocol.rs, over these ctypes layouts."""
    parts = [[version, MAX_LEVELS, MAX_SLOTS]] + [layout_words(t, f) for t, f in layout]
    acc = 0
    for i, p in enumerate(parts):
        acc ^= _rotl(fnv1a(p), i * 7)
    return acc


#: Hash of the protocol version, MAX_LEVELS, MAX_SLOTS and every payload layout.
LAYOUT_FINGERPRINT = layout_fingerprint()


def session_channel(seat: int, session: int, what: str) -> str:
    """Name of a session channel (``obs`` or ``act``): ``sim<seat>/<session hex>/<what>``."""
    return f"sim{seat}/{session:016x}/{what}"


def put_name(field, s: str) -> None:
    """Writes ``s`` zero-padded into a ``u8 × NAME_LEN`` field, cut at a character boundary."""
    raw = s.encode("utf-8")
    n = min(len(raw), NAME_LEN)
    while n > 0 and n < len(raw) and (raw[n] & 0xC0) == 0x80:
        n -= 1
    ctypes.memset(ctypes.addressof(field), 0, NAME_LEN)
    ctypes.memmove(ctypes.addressof(field), raw[:n], n)


def get_name(field) -> str:
    """Reads a zero-padded name field."""
    raw = bytes(field)
    end = raw.find(b"\0")
    return raw[: end if end >= 0 else NAME_LEN].decode("utf-8", "replace")


def check_run_id(run_id: str) -> None:
    """Raises ValueError unless ``run_id`` can name files and services (1–48 of A-Z a-z 0-9 _ -)."""
    ok = (
        0 < len(run_id) <= 48
        and run_id.isascii()
        and all(c.isalnum() or c in "_-" for c in run_id)
    )
    if not ok:
        raise ValueError(
            f"run id {run_id!r}: use 1 to 48 characters of A-Z, a-z, 0-9, `_` and `-`"
        )
