#!/usr/bin/env python3
"""A Python simulator of fgrl's walker_7_main agent without physics: every
reset and step writes a constant observation, every step earns 1 and an
episode lasts the run's env.max_steps (or --max-steps) steps. What remains is
the cost of the protocol in Python: use it to measure the Python client's
round trip and per-batch overhead (``--stats-json``), e.g.::

    fgrl launch configs/external/gymnasium-walker.toml --set env.max_steps=200 \\
      --set 'processes.external.command=["../../.venv/bin/python", "../../clients/python/examples/null_sim.py", "--slots", "8", "--print-stats"]'
"""

import argparse
import os
import sys

import numpy as np

from fgrl_client import AgentSpec, Simulator, morphology

class NullWalker:
    """The time limit is --max-steps, else the run's env.max_steps (from the
    join reply, known once the simulator has joined)."""

    def __init__(self, sim, max_steps):
        self.sim = sim
        self.fixed = max_steps
        self.max_steps = max_steps or 1000
        self.t = 0
        self.obs = np.zeros((7, 20), np.float32)
        self.obs[:, 19] = morphology("walker_7_main").depths()
        self.obs[:, 2] = 1.0

    def reset_into(self, seed, out):
        if self.fixed is None and self.sim.run_max_steps:
            self.max_steps = self.sim.run_max_steps
        self.t = 0
        out[...] = self.obs

    def step_into(self, actions, out):
        self.t += 1
        out[...] = self.obs
        return 1.0, False, self.t >= self.max_steps


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id")
    ap.add_argument("--slots", type=int, default=4)
    ap.add_argument("--max-steps", type=int)
    ap.add_argument("--stats-json", default=os.environ.get("FGRL_SIM_STATS_JSON"))
    ap.add_argument("--print-stats", action="store_true")
    a = ap.parse_args()
    sim = Simulator(AgentSpec(morphology="walker_7_main", name="null-walker", max_steps=a.max_steps or 0),
                    slots=a.slots, run_id=a.run_id)
    return sim.run([NullWalker(sim, a.max_steps) for _ in range(a.slots)], "null_sim", a.stats_json, a.print_stats)


if __name__ == "__main__":
    sys.exit(main())
