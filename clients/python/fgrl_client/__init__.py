"""Python client of fgrl's simulator protocol (iceoryx2 shared memory).

A simulator process hosts environment slots for a running fgrl run: it joins
the run by its id, declaring its agent, and then answers every action batch
of the run's policy with one observation batch::

    from fgrl_client import AgentSpec, Simulator

    sim = Simulator(AgentSpec(morphology="walker_7_main", name="my walker"), slots=4)
    sim.serve(envs)          # envs[k].reset(seed) / envs[k].step(actions)

See ``clients/python/README.md``.
"""

from .client import AgentSpec, Batch, Simulator, reap_dead_nodes, run_config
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
from .morphologies import MORPHOLOGIES, Morphology, morphology
from .protocol import LAYOUT_FINGERPRINT, MAX_SLOTS, PROTOCOL_VERSION, SlotKind
from .stats import Stats

__version__ = "0.1.0"

__all__ = [
    "AgentSpec",
    "Batch",
    "Simulator",
    "Stats",
    "FgrlError",
    "IceoryxError",
    "PolicyGone",
    "ProtocolError",
    "ProtocolVersionMismatch",
    "Refused",
    "RunNotFound",
    "Stopped",
    "MORPHOLOGIES",
    "Morphology",
    "morphology",
    "LAYOUT_FINGERPRINT",
    "MAX_SLOTS",
    "PROTOCOL_VERSION",
    "SlotKind",
    "reap_dead_nodes",
    "run_config",
]
