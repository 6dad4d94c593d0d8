"""The simulator side of fgrl's protocol: join a run, then answer every action
batch of the policy with one observation batch for all slots.

The same exchange as ``runtime/ipc/src/client.rs``:

1. open an iceoryx2 node in the run (prefix ``fgrl_<run id>_``, node name
   ``sim<seat>-<nonce>`` when started by ``fgrl launch``, else
   ``ext-<nonce>``: the policy tells that a simulator died by that suffix);
2. send a :class:`~fgrl_client.protocol.JoinRequest` (the agent, its edges as
   payload) on ``join`` every 250 ms until the :class:`JoinReply` with the
   same nonce arrives on ``join/reply``;
3. open the session channels ``sim<seat>/<session>/act`` (receive) and
   ``…/obs`` (send), send one all-idle batch ("ready");
4. for every action batch: carry out each slot's command (reset from a seed,
   step with the slot's action rows, or nothing) and publish one observation
   batch with a report per slot; stop on ``control = SHUTDOWN``;
5. when the policy goes away (its ports disappear), join again.

Every wait blocks in an iceoryx2 WaitSet (250 ms liveness tick), never spins.
Observations are written straight into the loaned shared-memory sample and
actions are read from the received one (numpy views over the payload).
"""

from __future__ import annotations

import ctypes
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Iterator, List, Optional, Sequence, Tuple

import numpy as np

import iceoryx2 as iox2

from . import protocol as p
from .errors import (
    FgrlError,
    IceoryxError,
    PolicyGone,
    ProtocolError,
    ProtocolVersionMismatch,
    Refused,
    RunNotFound,
    Stopped,
)
from .morphologies import morphology as _morphology
from .stats import Stats

_ACT_SLOTS_OFFSET = p.ActHeader.slots.offset
_OBS_SLOTS_OFFSET = p.ObsHeader.slots.offset


def _ice(what: str, e: BaseException) -> IceoryxError:
    return IceoryxError(f"iceoryx2: {what}: {type(e).__name__}: {e}")


# ----------------------------------------------------------------- the agent


def _norm_edges(edges) -> List[Tuple[int, int]]:
    return sorted({(min(int(i), int(j)), max(int(i), int(j))) for i, j in edges})


@dataclass
class AgentSpec:
    """The agent a simulator declares when it joins: nodes, sizes, edges.

    With ``morphology`` (e.g. ``"walker_7_main"``) the nodes, edges and sizes
    are those of fgrl's morphology of that name; sizes given as well must
    agree with it (checked here, before joining).
    """

    num_nodes: Optional[int] = None
    obs_dim: Optional[int] = None
    action_dim: Optional[int] = None
    edges: Optional[Sequence[Tuple[int, int]]] = None
    morphology: Optional[str] = None
    feature_dim: Optional[int] = None
    name: str = "python simulator"
    max_steps: int = 0

    def __post_init__(self) -> None:
        if self.morphology is not None:
            m = _morphology(self.morphology)
            mine = (self.num_nodes, self.obs_dim, self.action_dim, self.feature_dim)
            theirs = (m.num_nodes, m.obs_dim, m.action_dim, m.feature_dim)
            for label, a, b in zip(
                ("num_nodes", "obs_dim", "action_dim", "feature_dim"), mine, theirs
            ):
                if a is not None and a != b:
                    raise ValueError(
                        f"AgentSpec: {label} = {a}, but morphology {m.name!r} has "
                        f"{m.num_nodes} nodes × {m.obs_dim} observation values, "
                        f"{m.action_dim} action values, {m.feature_dim} static features per node"
                    )
            self.num_nodes, self.obs_dim = m.num_nodes, m.obs_dim
            self.action_dim, self.feature_dim = m.action_dim, m.feature_dim
            if self.edges is not None and _norm_edges(self.edges) != _norm_edges(m.edges):
                raise ValueError(
                    f"AgentSpec: edges {list(self.edges)} differ from morphology "
                    f"{m.name!r}'s {list(m.edges)}"
                )
            self.edges = list(m.edges)
        missing = [
            k for k in ("num_nodes", "obs_dim", "action_dim") if getattr(self, k) is None
        ]
        if missing:
            raise ValueError(
                f"AgentSpec: give {', '.join(missing)} (or morphology=, e.g. 'walker_7_main')"
            )
        self.feature_dim = self.feature_dim or 0
        self.edges = [(int(i), int(j)) for i, j in (self.edges or [])]
        for k, (i, j) in enumerate(self.edges):
            if not (0 <= i < self.num_nodes and 0 <= j < self.num_nodes) or i == j:
                raise ValueError(
                    f"AgentSpec: edges[{k}] = ({i}, {j}): nodes are 0..{self.num_nodes} "
                    "and an edge joins two different nodes"
                )
        for k in ("num_nodes", "obs_dim", "action_dim"):
            if getattr(self, k) < 1:
                raise ValueError(f"AgentSpec: {k} must be at least 1")
        if self.feature_dim > self.obs_dim:
            raise ValueError(
                f"AgentSpec: feature_dim = {self.feature_dim} exceeds obs_dim = {self.obs_dim}"
            )

    @property
    def obs_len(self) -> int:
        """Observation values per slot (``num_nodes × obs_dim``)."""
        return self.num_nodes * self.obs_dim

    @property
    def act_len(self) -> int:
        """Action values per slot (``num_nodes × action_dim``)."""
        return self.num_nodes * self.action_dim

    @property
    def obs_shape(self) -> Tuple[int, int]:
        return (self.num_nodes, self.obs_dim)

    @property
    def act_shape(self) -> Tuple[int, int]:
        return (self.num_nodes, self.action_dim)


# ------------------------------------------------------------ iceoryx2 ports


def run_config(run_id: str):
    """The iceoryx2 config of a run: the global one with prefix ``fgrl_<run id>_``."""
    p.check_run_id(run_id)
    iox2.set_log_level(iox2.LogLevel.Error)
    config = iox2.config.global_config()
    config.global_cfg.prefix = iox2.FileName.new(f"fgrl_{run_id}_")
    return config


def reap_dead_nodes(config) -> List[str]:
    """Removes the resources of the run's dead nodes; returns their names."""
    removed = []
    try:
        states = iox2.Node.list(iox2.ServiceType.Ipc, config)
    except Exception as e:  # noqa: BLE001 - reported, not fatal
        raise _ice("listing nodes", e) from e
    for s in states:
        if isinstance(s, iox2.NodeState.Dead):
            view = s._0
            try:
                d = view.details
                name = d.name.as_str() if d is not None else ""
            except Exception:  # noqa: BLE001
                name = ""
            try:
                view.try_remove_stale_resources()
                removed.append(name)
            except Exception:  # noqa: BLE001 - another process may be removing it
                pass
    return removed


class _Channel:
    """A publish-subscribe service of ``fgrl/<run id>/<channel>`` and its paired event service."""

    def __init__(self, node, run_id, channel, element, header, senders, receivers):
        self.name = channel
        try:
            sname = iox2.ServiceName.new(f"fgrl/{run_id}/{channel}")
            self.pubsub = (
                node.service_builder(sname)
                .publish_subscribe(iox2.Slice[element])
                .user_header(header)
                .max_publishers(senders)
                .max_subscribers(receivers)
                .max_nodes(p.max_nodes(senders, receivers))
                .history_size(p.HISTORY_SIZE)
                .subscriber_max_buffer_size(p.SUBSCRIBER_MAX_BUFFER_SIZE)
                .subscriber_max_borrowed_samples(p.SUBSCRIBER_MAX_BORROWED_SAMPLES)
                .open_or_create()
            )
        except Exception as e:  # noqa: BLE001
            raise _ice(f"service {channel} (header {header.type_name()})", e) from e
        try:
            self.event = (
                node.service_builder(sname)
                .event()
                .max_notifiers(senders)
                .max_listeners(receivers)
                .max_nodes(p.max_nodes(senders, receivers))
                .open_or_create()
            )
        except Exception as e:  # noqa: BLE001
            raise _ice(f"event service {channel}", e) from e


class _Sender:
    def __init__(self, ch: _Channel, initial_len: int):
        self.ch = ch
        try:
            self.publisher = (
                ch.pubsub.publisher_builder()
                .initial_max_slice_len(max(1, initial_len))
                .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
                .create()
            )
            self.notifier = ch.event.notifier_builder().create()
        except Exception as e:  # noqa: BLE001
            raise _ice(f"sender of {ch.name}", e) from e

    def connected(self) -> bool:
        return (
            self.ch.pubsub.dynamic_config.number_of_subscribers > 0
            and self.ch.event.dynamic_config.number_of_listeners > 0
        )

    def loan(self, n: int):
        try:
            return self.publisher.loan_slice_uninit(n)
        except Exception as e:  # noqa: BLE001
            raise _ice(f"loan on {self.ch.name}", e) from e

    def send(self, uninit) -> None:
        try:
            uninit.assume_init().send()
            self.notifier.notify()
        except Exception as e:  # noqa: BLE001
            raise _ice(f"send on {self.ch.name}", e) from e

    def close(self) -> None:
        for port in (self.notifier, self.publisher):
            try:
                port.delete()
            except Exception:  # noqa: BLE001
                pass


class _Receiver:
    def __init__(self, ch: _Channel):
        self.ch = ch
        try:
            self.subscriber = ch.pubsub.subscriber_builder().create()
            self.listener = ch.event.listener_builder().create()
        except Exception as e:  # noqa: BLE001
            raise _ice(f"receiver of {ch.name}", e) from e

    def try_receive(self):
        """The next sample, if any (consumes pending wake-ups first)."""
        try:
            self.listener.try_wait()
            return self.subscriber.receive()
        except Exception as e:  # noqa: BLE001
            raise _ice(f"receive on {self.ch.name}", e) from e

    def connected(self) -> bool:
        return self.ch.pubsub.dynamic_config.number_of_publishers > 0

    def close(self) -> None:
        for port in (self.listener, self.subscriber):
            try:
                port.delete()
            except Exception:  # noqa: BLE001
                pass


class _Memory:
    """``__array_interface__`` of raw memory, for zero-copy numpy views."""

    __slots__ = ("__array_interface__",)

    def __init__(self, address: int, shape, typestr: str, readonly: bool):
        self.__array_interface__ = {
            "data": (address, readonly),
            "shape": shape,
            "typestr": typestr,
            "version": 3,
        }


_F32 = np.dtype(np.float32).str
_CMD_SIZE = ctypes.sizeof(p.SlotCommand)
_REP_SIZE = ctypes.sizeof(p.SlotReport)
# Byte offsets inside a SlotCommand / SlotReport (the tag is copied as bytes).
_CMD_TAG = p.SlotCommand.tag.offset
_REP_TAG = p.SlotReport.tag.offset
_TAG_SIZE = ctypes.sizeof(p.EpisodeTag)
assert (p.SlotCommand.kind.offset, p.SlotCommand.seed.offset, _CMD_TAG) == (0, 8, 16)
assert p.EpisodeTag.generation.offset == 0
assert [getattr(p.SlotReport, f).offset for f in ("kind", "flags", "reward", "success", "nmi")] == [
    0, 4, 8, 12, 16
]


def _f32_view(address: int, shape, readonly: bool) -> np.ndarray:
    return np.asarray(_Memory(address, shape, _F32, readonly))


class _ObsPrefix(ctypes.Structure):
    """The fields of an ObsHeader before its reports."""

    _fields_ = p.ObsHeader._fields_[:-1]


assert ctypes.sizeof(_ObsPrefix) == _OBS_SLOTS_OFFSET


class _Reports:
    """The SlotReports of one simulator, built in a reused buffer and copied
    into each observation sample's header at once."""

    def __init__(self) -> None:
        self.raw = np.zeros((p.MAX_SLOTS, _REP_SIZE), np.uint8)
        self.u32 = self.raw.view(np.uint32)
        self.f32 = self.raw.view(np.float32)
        self.address = self.raw.ctypes.data
        self.f32[:, 3] = np.nan  # success
        self.f32[:, 4] = np.nan  # nmi


# ------------------------------------------------------------------- batches


class Batch:
    """One action batch of the policy and the observation batch that answers it.

    Valid until :meth:`reply`; ``actions``, ``obs``, ``kinds`` and ``seeds``
    are views into shared memory (do not keep them past the reply):

    * ``kinds`` (slots,) u32: :class:`~fgrl_client.protocol.SlotKind` of each slot,
    * ``seeds`` (slots,) u64: the reset seed (for ``RESET`` slots),
    * ``actions`` (slots, num_nodes, action_dim) f32, read-only (for ``STEP`` slots),
    * ``obs`` (slots, num_nodes, obs_dim) f32, zeroed, to be written: the first
      observation after a reset, the next one after a step,
    * ``rewards`` (slots,) f32, ``terminated`` / ``truncated`` (slots,) bool:
      to be set for ``STEP`` slots (plain arrays, copied into the reports).
    """

    def __init__(self, sim: "Simulator", sample, recv_ns: int, step: int):
        a = sim.agent
        n = sim.slots
        self._sim = sim
        self._act = sample
        self.recv_ns = recv_ns
        self.step = step
        raw = np.asarray(
            _Memory(sample.user_header_ptr + _ACT_SLOTS_OFFSET, (n, _CMD_SIZE), "|u1", True)
        )
        self._commands = raw
        u64 = raw.view(np.uint64)
        self.kinds = raw.view(np.uint32)[:, 0]
        self.seeds = u64[:, 1]
        self._generations = u64[:, 2]
        self.actions = _f32_view(sample.payload_ptr, (n,) + a.act_shape, True)
        self._out = sim._obs_tx.loan(n * a.obs_len)
        self.obs = _f32_view(self._out.payload_ptr, (n,) + a.obs_shape, False)
        self.obs.fill(0.0)
        self.rewards = np.zeros(n, np.float32)
        self.terminated = np.zeros(n, bool)
        self.truncated = np.zeros(n, bool)
        self.success: Optional[np.ndarray] = None
        self.nmi: Optional[np.ndarray] = None
        self.replied = False

    @property
    def resets(self) -> np.ndarray:
        """Indices of the slots to reset."""
        return np.flatnonzero(self.kinds == p.SlotKind.RESET)

    @property
    def steps(self) -> np.ndarray:
        """Indices of the slots to step."""
        return np.flatnonzero(self.kinds == p.SlotKind.STEP)

    @property
    def generation(self) -> int:
        """The generation of the batch's episodes (idle slots carry zero tags)."""
        return int(self._generations.max())

    def reply(
        self,
        obs=None,
        rewards=None,
        terminated=None,
        truncated=None,
        success=None,
        nmi=None,
    ) -> None:
        """Publishes the observation batch (``obs`` is copied into the sample
        unless the observations were written into :attr:`obs` already) and
        releases the action sample. ``success`` / ``nmi`` (per slot, NaN =
        none) are reported for slots whose episode ends."""
        if self.replied:
            raise RuntimeError("this batch was answered already")
        n = self._sim.slots
        if obs is not None and obs is not self.obs:
            obs = np.asarray(obs, dtype=np.float32)
            want = (n,) + self._sim.agent.obs_shape
            if obs.shape != want:
                raise ValueError(
                    f"observations of shape {obs.shape}; this simulator sends {want} "
                    f"(slots × num_nodes × obs_dim)"
                )
            self.obs[...] = obs
        for label, v, dt in (
            ("rewards", rewards, np.float32),
            ("terminated", terminated, bool),
            ("truncated", truncated, bool),
        ):
            if v is not None:
                v = np.asarray(v, dtype=dt)
                if v.shape not in ((), (n,)):
                    raise ValueError(f"{label} of shape {v.shape}; expected ({n},)")
                getattr(self, label)[...] = v
        if success is not None:
            self.success = np.broadcast_to(np.asarray(success, np.float32), (n,))
        if nmi is not None:
            self.nmi = np.broadcast_to(np.asarray(nmi, np.float32), (n,))
        self._publish()

    def _publish(self) -> None:
        sim = self._sim
        n = sim.slots
        reps = sim._reports
        kinds = self.kinds
        counts = np.bincount(kinds, minlength=3)
        u32 = reps.u32[:n]
        u32[:, 0] = kinds
        if len(counts) > 3:  # unknown commands are reported as idle
            u32[kinds > p.SlotKind.STEP, 0] = p.SlotKind.IDLE
        reps.raw[:n, _REP_TAG : _REP_TAG + _TAG_SIZE] = self._commands[:, _CMD_TAG : _CMD_TAG + _TAG_SIZE]
        # The policy reads reward and flags of STEP reports only.
        reps.f32[:n, 2] = self.rewards
        flags = self.truncated.astype(np.uint32)
        flags <<= 1
        flags |= self.terminated
        extra = self.success is not None or self.nmi is not None
        if extra:
            done = (flags != 0) & (kinds == p.SlotKind.STEP)
            for col, values, bit in ((3, self.success, p.Flags.HAS_SUCCESS), (4, self.nmi, p.Flags.HAS_NMI)):
                if values is not None:
                    has = done & ~np.isnan(values)
                    reps.f32[:n, col] = np.where(has, values, np.nan)
                    flags |= np.where(has, np.uint32(bit), np.uint32(0))
        u32[:, 1] = flags
        # Header: the reports (slots past n stay zero: nothing ever writes
        # them), then the prefix with the send time.
        header = self._out.user_header_ptr
        ctypes.memmove(header + _OBS_SLOTS_OFFSET, reps.address, n * _REP_SIZE)
        if extra:
            reps.f32[:n, 3:5] = np.nan
        pre = sim._prefix
        pre.step = self.step
        sent_ns = time.monotonic_ns()
        pre.sim_sent_ns = sent_ns
        ctypes.memmove(header, ctypes.addressof(pre), _OBS_SLOTS_OFFSET)
        # Drop every view into the samples before they go.
        self.obs = self.actions = self._commands = self.kinds = self.seeds = None
        self._generations = None
        sim._obs_tx.send(self._out)
        self._out = None
        self._act.delete()
        self._act = None
        self.replied = True
        st = sim.stats
        st.batches += 1
        st.resets += int(counts[p.SlotKind.RESET])
        st.env_steps += int(counts[p.SlotKind.STEP])
        sim._last_sent_ns = sent_ns
        st.hops["sim_step"].record(sent_ns - self.recv_ns)

    def _abandon(self) -> None:
        """Releases both samples without sending (the batch was not answered)."""
        self.obs = self.actions = self._commands = self.kinds = self.seeds = None
        self._generations = None
        for sample in (self._out, self._act):
            if sample is not None:
                try:
                    sample.delete()
                except Exception:  # noqa: BLE001
                    pass
        self._out = self._act = None

    def __repr__(self) -> str:
        kinds = None if self.kinds is None else self.kinds.tolist()
        return f"Batch(step={self.step}, kinds={kinds})"


# ----------------------------------------------------------------- simulator


class Simulator:
    """A simulator process of an fgrl run: hosts ``slots`` environments of ``agent``.

    ``run_id``, ``seat`` and ``managed`` default to what ``fgrl launch`` puts
    in the environment of a ``[processes.external] command``: ``FGRL_RUN_ID``,
    ``FGRL_SEAT`` and ``FGRL_MANAGED=1``. Without a seat the policy gives any
    free external seat (``processes.external.count``).

    Use :meth:`serve` with one environment per slot, or iterate
    :meth:`batches` and answer each with :meth:`Batch.reply`.
    """

    def __init__(
        self,
        agent: AgentSpec,
        slots: int = 1,
        run_id: Optional[str] = None,
        seat: Optional[int] = None,
        managed: Optional[bool] = None,
        join_timeout: float = 30.0,
        rejoin_timeout: float = 120.0,
        protocol_version: int = p.PROTOCOL_VERSION,
        quiet: bool = False,
    ):
        if not isinstance(agent, AgentSpec):
            raise TypeError("agent must be an AgentSpec")
        if not 1 <= int(slots) <= p.MAX_SLOTS:
            raise ValueError(f"a simulator hosts 1 to {p.MAX_SLOTS} environment slots, not {slots}")
        if run_id is None:
            run_id = os.environ.get("FGRL_RUN_ID")
            if not run_id:
                raise ValueError(
                    "no run id: pass run_id= or set FGRL_RUN_ID (`fgrl launch` prints the run id)"
                )
        p.check_run_id(run_id)
        if seat is None:
            s = os.environ.get("FGRL_SEAT")
            seat = int(s) if s not in (None, "") else None
        if managed is None:
            managed = os.environ.get("FGRL_MANAGED") == "1"
        self.agent = agent
        self.slots = int(slots)
        self.run_id = run_id
        self.seat = seat
        self.managed = bool(managed)
        self.join_timeout = float(join_timeout)
        self.rejoin_timeout = float(rejoin_timeout)
        self.protocol_version = int(protocol_version)
        self.quiet = quiet
        self.nonce = random.getrandbits(64) or 1
        self.stats = Stats()
        self.stats.info.update(
            name=agent.name, slots=self.slots, run_id=run_id, seat=seat, managed=self.managed
        )
        #: The seat and session given by the policy (after joining).
        self.seat_given: int = 0
        self.session: Optional[int] = None
        #: How long the policy waits for an answer to an action batch, seconds.
        self.step_timeout: Optional[float] = None
        #: The run's episode step limit (``env.max_steps``), from the join reply.
        self.run_max_steps: Optional[int] = None
        self._node = None
        self._obs_tx: Optional[_Sender] = None
        self._act_rx: Optional[_Receiver] = None
        self._last_sent_ns = 0
        self._act_name = ""
        self._guard = None
        self._guarded = None
        self._durations = {}
        self._waitset = None
        self._reports = _Reports()
        self._prefix = _ObsPrefix()

    # -------------------------------------------------------------- plumbing

    def node_name(self) -> str:
        if self.seat is not None and self.managed:
            return f"sim{self.seat}-{self.nonce:016x}"
        return f"ext-{self.nonce:016x}"

    def _log(self, msg: str) -> None:
        if not self.quiet:
            print(f"fgrl simulator {self.agent.name}: {msg}", file=sys.stderr, flush=True)

    def _open(self) -> None:
        if self._node is not None:
            return
        self._config = run_config(self.run_id)
        removed = reap_dead_nodes(self._config)
        if removed and not self.quiet:
            self._log(
                f"removed the leftovers of {len(removed)} dead process(es) of run {self.run_id}"
            )
        try:
            self._node = (
                iox2.NodeBuilder.new()
                .name(iox2.NodeName.new(self.node_name()))
                .config(self._config)
                .signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests)
                .create(iox2.ServiceType.Ipc)
            )
            self._waitset = (
                iox2.WaitSetBuilder.new()
                .signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests)
                .create(iox2.ServiceType.Ipc)
            )
        except Exception as e:  # noqa: BLE001
            raise _ice("creating the node", e) from e
        node = self._node
        self._join_tx = _Sender(
            _Channel(node, self.run_id, p.JOIN_CHANNEL, ctypes.c_uint32, p.JoinRequest,
                     p.JOIN_PORTS, 1),
            256,
        )
        self._reply_rx = _Receiver(
            _Channel(node, self.run_id, p.REPLY_CHANNEL, ctypes.c_uint8, p.JoinReply,
                     1, p.JOIN_PORTS)
        )

    def close(self) -> None:
        """Removes this simulator's ports and node from the run."""
        self._detach()
        self._close_session()
        for port in ("_reply_rx", "_join_tx"):
            x = getattr(self, port, None)
            if x is not None:
                x.close()
                setattr(self, port, None)
        if getattr(self, "_waitset", None) is not None:
            try:
                self._waitset.delete()
            except Exception:  # noqa: BLE001
                pass
            self._waitset = None
        if self._node is not None:
            try:
                self._node.delete()
            except Exception:  # noqa: BLE001
                pass
            self._node = None

    def __enter__(self) -> "Simulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _detach(self) -> None:
        if self._guard is not None:
            try:
                self._guard.delete()
            except Exception:  # noqa: BLE001
                pass
        self._guard = self._guarded = None

    def _wait(self, listener, secs: float) -> bool:
        """Blocks until ``listener`` has an event (True) or ``secs`` pass
        (False). The listener stays attached to the WaitSet until another one
        is waited on (an event that came before the wait wakes it at once)."""
        if self._guarded is not listener:
            self._detach()
            try:
                self._guard = self._waitset.attach_notification(listener)
            except Exception as e:  # noqa: BLE001
                raise _ice("attaching to the waitset", e) from e
            self._guarded = listener
        d = self._durations.get(secs)
        if d is None:
            d = self._durations[secs] = iox2.Duration.from_secs_f64(secs)
        try:
            ids, result = self._waitset.wait_and_process_with_timeout(d)
        except Exception as e:  # noqa: BLE001
            raise _ice("waiting", e) from e
        if result in (iox2.WaitSetRunResult.Interrupt, iox2.WaitSetRunResult.TerminationRequest):
            raise Stopped()
        return bool(ids)

    def _sleep(self, secs: float) -> None:
        try:
            self._node.wait(iox2.Duration.from_secs_f64(secs))
        except Exception as e:  # noqa: BLE001
            raise Stopped() from e

    # ----------------------------------------------------------------- join

    def _request(self) -> Tuple[p.JoinRequest, List[int]]:
        a = self.agent
        r = p.JoinRequest()
        r.version = self.protocol_version
        r.flags = p.JoinFlags.MANAGED if self.managed else 0
        r.fingerprint = p.LAYOUT_FINGERPRINT
        r.nonce = self.nonce
        r.pid = os.getpid()
        r.seat = p.ANY_SEAT if self.seat is None else int(self.seat)
        r.num_slots = self.slots
        r.num_nodes = a.num_nodes
        r.obs_dim = a.obs_dim
        r.action_dim = a.action_dim
        r.feature_dim = a.feature_dim
        r.num_edges = len(a.edges)
        r.max_steps = int(a.max_steps or 0)
        p.put_name(r.name, a.name)
        p.put_name(r.morphology, a.morphology or "")
        edges = [int(v) for e in a.edges for v in e]
        return r, edges

    def _join(self, first: bool) -> None:
        timeout = self.join_timeout if first else self.rejoin_timeout
        request, edges = self._request()
        t0 = time.monotonic()
        last_sent: Optional[float] = None
        while True:
            while True:
                s = self._reply_rx.try_receive()
                if s is None:
                    break
                try:
                    r = p.JoinReply.from_buffer_copy(
                        ctypes.string_at(s.user_header_ptr, ctypes.sizeof(p.JoinReply))
                    )
                    n = s.header.number_of_elements
                    message = ctypes.string_at(s.payload_ptr, n).decode("utf-8", "replace")
                finally:
                    s.delete()
                if r.nonce != self.nonce:
                    continue
                mismatch = (
                    r.version != self.protocol_version or r.fingerprint != p.LAYOUT_FINGERPRINT
                )
                if r.status != p.JoinStatus.ACCEPTED:
                    if mismatch:
                        raise ProtocolVersionMismatch(self.run_id, message)
                    raise Refused(self.run_id, message)
                if mismatch:
                    raise ProtocolVersionMismatch(
                        self.run_id,
                        f"{p.REPLY_CHANNEL}: protocol version {r.version} / layout "
                        f"{r.fingerprint:#018x}, expected {self.protocol_version} / "
                        f"{p.LAYOUT_FINGERPRINT:#018x} (mixed fgrl builds?)",
                    )
                self.seat_given = int(r.seat)
                self.session = int(r.session)
                self.step_timeout = r.step_timeout_ms / 1e3
                self.run_max_steps = int(r.max_steps) or None
                return
            if time.monotonic() - t0 > timeout:
                if first:
                    raise RunNotFound(self.run_id, timeout)
                raise PolicyGone(self.run_id, timeout)
            now = time.monotonic()
            if (last_sent is None or now - last_sent >= p.JOIN_RESEND) and self._join_tx.connected():
                sample = self._join_tx.loan(len(edges))
                ctypes.memmove(sample.user_header_ptr, ctypes.addressof(request),
                               ctypes.sizeof(p.JoinRequest))
                if edges:
                    arr = (ctypes.c_uint32 * len(edges))(*edges)
                    ctypes.memmove(sample.payload_ptr, arr, ctypes.sizeof(arr))
                self._join_tx.send(sample)
                last_sent = now
            if not self._wait(self._reply_rx.listener, p.JOIN_RESEND):
                # A dead policy's ports hold the channels until someone removes them.
                reap_dead_nodes(self._config)

    # -------------------------------------------------------------- session

    def _open_session(self) -> None:
        seat, session = self.seat_given, self.session
        node = self._node
        self._act_name = p.session_channel(seat, session, "act")
        self._act_rx = _Receiver(
            _Channel(node, self.run_id, self._act_name, ctypes.c_float, p.ActHeader, 1, 1)
        )
        self._obs_tx = _Sender(
            _Channel(node, self.run_id, p.session_channel(seat, session, "obs"), ctypes.c_float,
                     p.ObsHeader, 1, 1),
            self.slots * self.agent.obs_len,
        )
        t0 = time.monotonic()
        while not self._obs_tx.connected():
            if time.monotonic() - t0 > 10.0:
                raise ProtocolError(
                    f"timed out after 10 s waiting for the receiver of "
                    f"{p.session_channel(seat, session, 'obs')}"
                )
            self._sleep(0.002)
        # Ready: an all-idle batch tells the policy the session is open.
        n = self.slots * self.agent.obs_len
        out = self._obs_tx.loan(n)
        ctypes.memset(out.payload_ptr, 0, 4 * n)
        ctypes.memset(out.user_header_ptr, 0, ctypes.sizeof(p.ObsHeader))
        h = p.ObsHeader.from_address(out.user_header_ptr)
        h.version = p.PROTOCOL_VERSION
        h.fingerprint = p.LAYOUT_FINGERPRINT
        h.sim_id = seat
        h.num_slots = self.slots
        h.obs_len = self.agent.obs_len
        h.sim_sent_ns = time.monotonic_ns()
        del h
        self._obs_tx.send(out)
        self._last_sent_ns = time.monotonic_ns()
        self.stats.sessions += 1
        pre = self._prefix
        pre.version = p.PROTOCOL_VERSION
        pre.fingerprint = p.LAYOUT_FINGERPRINT
        pre.sim_id = seat
        pre.num_slots = self.slots
        pre.obs_len = self.agent.obs_len

    def _close_session(self) -> None:
        if self._act_rx is not None and self._guarded is self._act_rx.listener:
            self._detach()
        for port in ("_act_rx", "_obs_tx"):
            x = getattr(self, port, None)
            if x is not None:
                x.close()
                setattr(self, port, None)

    def _session(self) -> Iterator[Batch]:
        """Batches of one session; returns True at the end of the run, False
        when the policy went away."""
        slots, act_len = self.slots, self.agent.act_len
        while True:
            sample = self._act_rx.try_receive()
            if sample is None:
                if not self._wait(self._act_rx.listener, p.LIVENESS_TICK):
                    # Idle: is the policy still there? (A killed one's ports
                    # linger until its node is removed.)
                    reap_dead_nodes(self._config)
                    if not self._act_rx.connected() or not self._obs_tx.connected():
                        return False
                continue
            recv_ns = time.monotonic_ns()
            st = self.stats
            if self._last_sent_ns:
                st.hops["wait"].record(recv_ns - self._last_sent_ns)
            h = p.ActHeader.from_address(sample.user_header_ptr)
            version, fingerprint = h.version, h.fingerprint
            if version != p.PROTOCOL_VERSION or fingerprint != p.LAYOUT_FINGERPRINT:
                del h
                sample.delete()
                raise ProtocolVersionMismatch(
                    self.run_id,
                    f"{self._act_name}: protocol version {version} / layout {fingerprint:#018x}, "
                    f"expected {p.PROTOCOL_VERSION} / {p.LAYOUT_FINGERPRINT:#018x} "
                    "(mixed fgrl builds?)",
                )
            control, num_slots, action_len = h.control, h.num_slots, h.action_len
            step, obs_sent_ns, policy_done_ns = h.step, h.obs_sent_ns, h.policy_done_ns
            del h
            if control == p.Control.SHUTDOWN:
                sample.delete()
                return True
            elems = sample.header.number_of_elements
            if num_slots != slots or action_len != act_len or elems < slots * act_len:
                sample.delete()
                raise ProtocolError(
                    f"{self._act_name}: {num_slots} slots × {action_len} actions "
                    f"({elems} values), this simulator has {slots} × {act_len}"
                )
            if policy_done_ns:
                st.hops["policy_to_sim"].record(recv_ns - policy_done_ns)
            if obs_sent_ns:
                st.hops["round_trip"].record(recv_ns - obs_sent_ns)
            batch = Batch(self, sample, recv_ns, step)
            st.last_generation = batch.generation
            try:
                yield batch
            finally:
                if not batch.replied:
                    batch._abandon()
            if not batch.replied:
                raise RuntimeError(
                    "a batch was not answered: call batch.reply() before taking the next one"
                )

    def batches(self) -> Iterator[Batch]:
        """Joins the run and yields every action batch until the run is over
        (then the iteration ends). Answer each with :meth:`Batch.reply` before
        taking the next. Re-joins by itself when the policy process is restarted."""
        self._open()
        first = True
        try:
            while True:
                self._join(first)
                if first:
                    self._log(
                        f"joined run {self.run_id} as seat {self.seat_given} "
                        f"({self.slots} slots, pid {os.getpid()})"
                    )
                first = False
                self.stats.info["seat"] = self.seat_given
                self._open_session()
                try:
                    over = yield from self._session()
                finally:
                    self._close_session()
                if over:
                    return
                self._log(f"the policy of run {self.run_id} went away; joining again")
        finally:
            self.close()

    # ---------------------------------------------------------------- serve

    def run(
        self,
        envs: Sequence,
        prog: str,
        stats_json: Optional[str] = None,
        print_stats: bool = False,
        seat: Optional[int] = None,
    ) -> int:
        """:meth:`serve` as a program's main part; returns its exit status: 0
        when the run is over, 130 when stopped by a signal, 2 on an fgrl error
        (printed after ``prog``). On the way out the stats go to
        ``stats_json`` (see :meth:`Stats.write_json`; ``seat`` names the file
        when the simulator never joined) and, with ``print_stats``, to stderr."""
        code = 0
        try:
            self.serve(envs)
        except Stopped:
            code = 130
        except FgrlError as e:
            print(f"{prog}: {e}", file=sys.stderr)
            code = 2
        finally:
            if stats_json:
                path = self.stats.write_json(stats_json, seat=self.seat_given if self.session else seat)
                print(f"{prog}: stats in {path}", file=sys.stderr)
            if print_stats:
                print(self.stats.format(), file=sys.stderr)
        return code

    def serve(self, envs: Sequence) -> Stats:
        """Serves ``envs`` (one per slot) until the run is over; returns the stats.

        An environment has ``reset(seed) -> obs`` and ``step(actions) -> (obs,
        reward, terminated, truncated)`` (a fifth ``info`` value is ignored;
        ``obs`` has shape ``(num_nodes, obs_dim)``, ``actions`` shape
        ``(num_nodes, action_dim)``). Instead it may have
        ``reset_into(seed, out)`` and ``step_into(actions, out) -> (reward,
        terminated, truncated)``, which write the observation into ``out``, a
        view into the shared-memory sample (no copy). Optional
        ``episode_stats() -> (success, nmi)`` (NaN = none), read when an
        episode ends. Every environment is reset once before joining to check
        the observation's shape.
        """
        envs = list(envs)
        if len(envs) != self.slots:
            raise ValueError(f"{len(envs)} environments for {self.slots} slots")
        want = self.agent.obs_shape
        for k, env in enumerate(envs):
            if hasattr(env, "reset_into"):
                out = np.zeros(want, np.float32)
                env.reset_into(0, out)
            else:
                obs = _first(env.reset(0))
                shape = np.shape(obs)
                if shape != want:
                    raise ValueError(
                        f"environment {k}: reset() returned observations of shape {shape}; "
                        f"the agent declares {want} (num_nodes × obs_dim)"
                    )
        success = np.full(self.slots, np.nan, np.float32)
        nmi = np.full(self.slots, np.nan, np.float32)
        into = [hasattr(e, "reset_into") and hasattr(e, "step_into") for e in envs]
        has_stats = [hasattr(e, "episode_stats") for e in envs]
        batches = self.batches()
        try:
            self._serve(batches, envs, into, has_stats, success, nmi)
        finally:
            batches.close()
        return self.stats

    def _serve(self, batches, envs, into, has_stats, success, nmi) -> None:
        env_hist = self.stats.hops["env"]
        any_stats = any(has_stats)
        RESET, STEP = p.SlotKind.RESET, p.SlotKind.STEP
        for batch in batches:
            t0 = time.monotonic_ns()
            obs, acts = batch.obs, batch.actions
            rewards, terminated, truncated = batch.rewards, batch.terminated, batch.truncated
            ended = 0
            for k, kind in enumerate(batch.kinds.tolist()):
                if kind == STEP:
                    env = envs[k]
                    if into[k]:
                        r, term, trunc = env.step_into(acts[k], obs[k])
                    else:
                        out = env.step(acts[k])
                        _put(obs, k, out[0], "step()")
                        r, term, trunc = out[1], out[2], out[3]
                    rewards[k] = r
                    if term:
                        terminated[k] = True
                    elif trunc:
                        truncated[k] = True
                    else:
                        continue
                    ended += 1
                    if has_stats[k]:
                        success[k], nmi[k] = env.episode_stats()
                elif kind == RESET:
                    env, seed = envs[k], int(batch.seeds[k])
                    if into[k]:
                        env.reset_into(seed, obs[k])
                    else:
                        _put(obs, k, _first(env.reset(seed)), "reset()")
            env_hist.record(time.monotonic_ns() - t0)
            self.stats.episodes += ended
            if any_stats and ended:
                batch.reply(success=success, nmi=nmi)
                success.fill(np.nan)
                nmi.fill(np.nan)
            else:
                batch.reply()


def _first(x):
    """``obs`` of ``obs`` or of gymnasium's ``(obs, info)``."""
    if isinstance(x, tuple) and len(x) == 2 and isinstance(x[1], dict):
        return x[0]
    return x


def _put(obs: np.ndarray, k: int, value, what: str) -> None:
    value = np.asarray(value, dtype=np.float32)
    if value.shape != obs.shape[1:]:
        raise ValueError(
            f"environment {k}: {what} returned observations of shape {value.shape}; "
            f"the agent declares {obs.shape[1:]} (num_nodes × obs_dim)"
        )
    obs[k] = value
