"""Timing of a simulator process: where the time of each step goes.

Per action batch (one wake-up of the simulator, all its slots):

* ``sim_step``: received the actions → published the observations (time in
  this process: the environments plus the protocol work),
* ``env``: of that, the time inside the environments' reset/step calls,
* ``wait``: published the observations → received the next actions (time
  waiting for the policy),
* ``round_trip``: the policy's echo of our publish time → received
  (same as fgrl's ``round_trip`` hop),
* ``policy_to_sim``: the policy had computed the actions → received
  (fgrl's ``policy_to_sim`` hop).

Durations go into log-scale histograms (64 buckets per octave, < 1.6 %
error, constant memory), so a long run costs nothing extra.
"""

from __future__ import annotations

import json
import os
import time
from typing import Dict, List, Optional

FORMAT = "fgrl-python-sim-stats-1"
HOPS = ("sim_step", "env", "wait", "round_trip", "policy_to_sim")

_SUB = 64
_OCTAVES = 48


class Histogram:
    """Counts of durations in ns, log-scale buckets."""

    __slots__ = ("counts", "count", "total", "max")

    def __init__(self) -> None:
        self.counts: List[int] = [0] * (_SUB + _SUB * _OCTAVES)
        self.count = 0
        self.total = 0
        self.max = 0

    def record(self, ns: int) -> None:
        if ns < 0:
            return
        if ns < _SUB:
            i = ns
        else:
            e = ns.bit_length() - 7
            i = _SUB + e * _SUB + ((ns >> e) - _SUB)
            if i >= len(self.counts):
                i = len(self.counts) - 1
        self.counts[i] += 1
        self.count += 1
        self.total += ns
        if ns > self.max:
            self.max = ns

    @staticmethod
    def _value(i: int) -> float:
        if i < _SUB:
            return float(i)
        e, m = divmod(i - _SUB, _SUB)
        lo = (m + _SUB) << e
        return lo + ((1 << e) - 1) / 2.0

    def quantile(self, q: float) -> float:
        """The q-quantile in ns (0 when empty)."""
        if self.count == 0:
            return 0.0
        rank = max(1, int(q * self.count + 0.999999))
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(self._value(i), float(self.max))
        return float(self.max)

    def summary(self) -> Dict[str, float]:
        n = self.count
        return {
            "count": n,
            "mean_us": (self.total / n / 1e3) if n else 0.0,
            "p50_us": self.quantile(0.5) / 1e3,
            "p90_us": self.quantile(0.9) / 1e3,
            "p99_us": self.quantile(0.99) / 1e3,
            "max_us": self.max / 1e3,
            "total_s": self.total / 1e9,
        }


class Stats:
    """Counters and histograms of one simulator process."""

    def __init__(self) -> None:
        self.hops: Dict[str, Histogram] = {h: Histogram() for h in HOPS}
        self.batches = 0
        self.env_steps = 0
        self.resets = 0
        self.episodes = 0
        self.sessions = 0
        self.last_generation = 0
        self.started_ns = time.monotonic_ns()
        self.info: Dict[str, object] = {}

    def summary(self) -> Dict[str, object]:
        """Everything as a JSON-ready dict (times in µs unless named ``_s``)."""
        wall = (time.monotonic_ns() - self.started_ns) / 1e9
        step = self.hops["sim_step"]
        env = self.hops["env"]
        wait = self.hops["wait"]
        busy = step.total / 1e9
        return {
            "format": FORMAT,
            **self.info,
            "pid": os.getpid(),
            "wall_s": wall,
            "sessions": self.sessions,
            "batches": self.batches,
            "env_steps": self.env_steps,
            "resets": self.resets,
            "episodes": self.episodes,
            "last_generation": self.last_generation,
            "env_steps_per_s": self.env_steps / busy if busy > 0 else 0.0,
            "us_per_env_step": (env.total / 1e3 / (self.env_steps + self.resets))
            if self.env_steps + self.resets
            else 0.0,
            "us_per_batch_overhead": ((step.total - env.total) / 1e3 / step.count)
            if step.count
            else 0.0,
            "busy_fraction": busy / (busy + wait.total / 1e9) if busy + wait.total else 0.0,
            "hops": {h: self.hops[h].summary() for h in HOPS},
        }

    def format(self) -> str:
        """A short table for humans."""
        s = self.summary()
        lines = [
            f"fgrl python simulator {s.get('name', '')}: {s['batches']} batches, "
            f"{s['env_steps']} env steps, {s['resets']} resets, {s['episodes']} episodes, "
            f"{s['us_per_env_step']:.1f} µs per env step, "
            f"{s['us_per_batch_overhead']:.1f} µs protocol overhead per batch, "
            f"busy {100 * s['busy_fraction']:.0f} %",
            f"  {'hop':<14} {'count':>9} {'mean µs':>10} {'p50 µs':>10} {'p99 µs':>10} {'max µs':>10}",
        ]
        for h in HOPS:
            x = s["hops"][h]
            lines.append(
                f"  {h:<14} {x['count']:>9} {x['mean_us']:>10.1f} {x['p50_us']:>10.1f} "
                f"{x['p99_us']:>10.1f} {x['max_us']:>10.1f}"
            )
        return "\n".join(lines)

    def write_json(self, path: str, seat: Optional[int] = None) -> str:
        """Writes :meth:`summary` to ``path`` (``{seat}`` and ``{pid}`` are
        replaced), atomically; returns the path written."""
        path = path.replace("{seat}", str(seat if seat is not None else "any")).replace(
            "{pid}", str(os.getpid())
        )
        d = os.path.dirname(path)
        if d:
            os.makedirs(d, exist_ok=True)
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(self.summary(), f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
        return path
