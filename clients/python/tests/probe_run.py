#!/usr/bin/env python3
"""A simulator that probes a running fgrl run of the walker_7_main agent
(started by runtime/tests/python_sim.rs as the run's external command):

1. joins with wrong sizes, the wrong morphology and a wrong protocol version,
   and checks that the policy refuses each, in words naming both sides;
2. then serves the run through the low-level ``batches()`` API with a dummy
   walker (episodes of 10 steps, reward 1 per step) until the run is over.

Prints ``probe: ...`` lines; exits 1 when a check fails.
"""

import sys

import numpy as np

from fgrl_client import (
    PROTOCOL_VERSION,
    AgentSpec,
    ProtocolVersionMismatch,
    Refused,
    Simulator,
    morphology,
)

WALKER = morphology("walker_7_main")


def say(msg):
    print(f"probe: {msg}", file=sys.stderr, flush=True)


def expect_refusal(kind, want, **kw):
    sim = Simulator(quiet=True, join_timeout=60, **kw)
    try:
        next(sim.batches())
    except kind as e:
        for w in want:
            if w not in e.message:
                say(f"FAILED: {kind.__name__} without {w!r}: {e}")
                sys.exit(1)
        say(f"refused as expected ({kind.__name__}): {e.message}")
        return
    except Exception as e:  # noqa: BLE001
        say(f"FAILED: expected {kind.__name__}, got {type(e).__name__}: {e}")
        sys.exit(1)
    say(f"FAILED: {kind.__name__} expected, the run took the simulator")
    sys.exit(1)


def main():
    expect_refusal(
        Refused,
        ["7 nodes × 19 observation values", "7 nodes × 20 observation values"],
        agent=AgentSpec(num_nodes=7, obs_dim=19, action_dim=1, feature_dim=1,
                        edges=WALKER.edges, name="probe-sizes"),
    )
    expect_refusal(
        Refused,
        ['"cheetah_7_full"', '"walker_7_main"'],
        agent=AgentSpec(morphology="cheetah_7_full", name="probe-morphology"),
    )
    expect_refusal(
        ProtocolVersionMismatch,
        [f"version {PROTOCOL_VERSION + 1}", f"version {PROTOCOL_VERSION}"],
        agent=AgentSpec(morphology="walker_7_main", name="probe-version"),
        protocol_version=PROTOCOL_VERSION + 1,
    )

    slots = 3
    sim = Simulator(AgentSpec(morphology="walker_7_main", name="probe-serve"), slots=slots)
    t = np.zeros(slots, int)
    episodes = 0
    for batch in sim.batches():
        assert batch.obs.shape == (slots, 7, 20) and batch.actions.shape == (slots, 7, 1)
        assert not batch.actions.flags.writeable
        for k in batch.resets:
            t[k] = 0
            batch.obs[k, :, 19] = WALKER.depths()
            batch.obs[k, :, 0] = float(batch.seeds[k] % 7)
        for k in batch.steps:
            t[k] += 1
            a = batch.actions[k]
            assert np.all(np.isfinite(a)), a
            batch.obs[k, :, 1] = a[:, 0]
            batch.rewards[k] = 1.0
            batch.truncated[k] = t[k] >= 10
            episodes += int(t[k] >= 10)
        batch.reply()
    say(f"served {episodes} episodes through batches(), {sim.stats.batches} batches; done")


if __name__ == "__main__":
    main()
