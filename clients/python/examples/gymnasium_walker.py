#!/usr/bin/env python3
"""Gymnasium's Walker2d-v5 as an fgrl simulator: the seven bodies are the
seven workers of fgrl's ``walker_7_main`` agent.

``fgrl launch configs/external/gymnasium-walker.toml`` starts this script
(``[processes.external] command``); by hand, against a running run::

    .venv/bin/python clients/python/examples/gymnasium_walker.py --run-id ID --slots 4

Agent: fgrl's ``walker_7_main`` (node order torso, left1-3, right1-3, edges
along the body tree, 20 observation values per node, 1 action per node).
Gymnasium's bodies map by name: torso → torso, thigh_left / leg_left /
foot_left → left1-3, thigh / leg / foot → right1-3.

Observation row of a node, built from ``env.unwrapped.data`` exactly as
fgrl's ``ModularMujocoEnv::observe`` builds it from mjData
(sim/src/mujoco/env.rs):

====== ==============================================================
cols   value
====== ==============================================================
0..3   body position (``xpos``); x minus the torso's x
3..6   linear velocity of the body origin, clipped to ±10
6..9   angular velocity
9..12  orientation (``xquat``) as an exponential map (SMP's quat2expmap)
12..16 limb-type one-hot: torso 0, thigh 1, leg 2, foot 3
16     joint angle ``(deg(q) − lo)/(hi − lo)``; 0 for the torso
17..19 joint range ``((180 + lo)/360, (180 + hi)/360)``; 0 for the torso
19     graph distance from the torso (the static feature)
====== ==============================================================

Velocities are the body Jacobian of the last kinematics pass (``cdof``)
times the current ``qvel``, accumulated down the tree (mujoco's ``cvel``
recomputed with the post-step qvel, as fgrl does), the linear part moved from
the subtree centre of mass to the body origin. Gymnasium's joint ranges
differ from walker_7_main's (thigh and leg −150°..0°, foot ±45° instead of
±75°); the columns keep their meaning.

Actions: the six actuators (thigh, leg, foot, thigh_left, leg_left,
foot_left) take the action of their body's node; the torso's action is
ignored. Reward, termination and truncation are Gymnasium's (forward
velocity + healthy reward 1 − 0.001·Σa²; unhealthy outside 0.8 < z < 2,
|angle| < 1; time limit = the run's ``env.max_steps``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Optional

import numpy as np

import gymnasium as gym
import mujoco

from fgrl_client import AgentSpec, Simulator, morphology

MORPHOLOGY = "walker_7_main"
#: Gymnasium body of each walker_7_main node.
NODE_BODIES = ("torso", "thigh_left", "leg_left", "foot_left", "thigh", "leg", "foot")
#: Limb-type one-hot index by Gymnasium body name (fgrl's rule: torso 0, "1" 1, "2" 2, "3" 3).
LIMB_TYPES = {"torso": 0, "thigh": 1, "leg": 2, "foot": 3}
VEL_CLIP = 10.0
_Y_Z_X, _Z_X_Y = [1, 2, 0], [2, 0, 1]
F32_EPS = float(np.finfo(np.float32).eps)


def quat_to_expmap(q: np.ndarray) -> np.ndarray:
    """SMP's quat2expmap, row-wise over (n, 4) quaternions (w, x, y, z):
    ``θ·v/(|v| + ε)`` with ``θ = 2·atan2(|v|, w)`` folded into [0, π] by
    flipping the axis (θ > π → θ − 2π), ε = f32 machine epsilon."""
    v = q[:, 1:4]
    sin_half = np.sqrt(np.einsum("ij,ij->i", v, v))
    theta = 2.0 * np.arctan2(sin_half, q[:, 0])
    theta = np.where(theta > math.pi, theta - 2 * math.pi, theta)
    return v * (theta / (sin_half + F32_EPS))[:, None]


class WalkerLimbs:
    """One Gymnasium Walker2d-v5 with fgrl's per-limb observations."""

    def __init__(self, max_steps: int):
        self.max_steps = max_steps
        self.env = gym.make("Walker2d-v5", max_episode_steps=max_steps, disable_env_checker=True)
        m = self.env.unwrapped.model
        self.data = self.env.unwrapped.data
        body_id = {
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody)
        }
        missing = [b for b in NODE_BODIES if b not in body_id]
        if missing:
            raise RuntimeError(f"Walker2d-v5 has no bodies {missing} (bodies: {list(body_id)})")
        self.bodies = np.array([body_id[b] for b in NODE_BODIES])
        parent = m.body_parentid
        node_of_body = {b: k for k, b in enumerate(self.bodies)}
        # The tree must be walker_7_main's.
        walker = morphology(MORPHOLOGY)
        edges = sorted(
            (node_of_body[parent[b]], k)
            for k, b in enumerate(self.bodies)
            if parent[b] in node_of_body
        )
        if edges != sorted(walker.edges):
            raise RuntimeError(f"Walker2d-v5's body tree {edges} is not {MORPHOLOGY}'s {walker.edges}")
        # Per body: which dofs move it (its own and its ancestors').
        self.ancestry = np.zeros((m.nbody, m.nv))
        for b in range(1, m.nbody):
            self.ancestry[b] = self.ancestry[parent[b]]
            a, n = m.body_dofadr[b], m.body_dofnum[b]
            self.ancestry[b, a : a + n] = 1.0
        self.ancestry = self.ancestry[self.bodies]
        self.roots = m.body_rootid[self.bodies]
        self.static = np.zeros((7, 20), np.float32)
        self.joint_qpos = np.zeros(7, int)
        self.joint_lo = np.zeros(7)
        self.joint_span = np.ones(7)
        self.has_joint = np.zeros(7, bool)
        for k, name in enumerate(NODE_BODIES):
            self.static[k, 12 + LIMB_TYPES[name.split("_")[0]]] = 1.0
            self.static[k, 19] = walker.depths()[k]
            if k == 0:
                continue
            b = self.bodies[k]
            if m.body_jntnum[b] != 1:
                raise RuntimeError(f"body {name} must have exactly one joint")
            j = m.body_jntadr[b]
            lo, hi = np.degrees(m.jnt_range[j])
            self.has_joint[k] = True
            self.joint_qpos[k] = m.jnt_qposadr[j]
            self.joint_lo[k], self.joint_span[k] = lo, hi - lo
            self.static[k, 17] = (180.0 + lo) / 360.0
            self.static[k, 18] = (180.0 + hi) / 360.0
        # Actuator u drives the joint of node actuator_node[u].
        self.actuator_node = np.array(
            [node_of_body[m.jnt_bodyid[m.actuator_trnid[u, 0]]] for u in range(m.nu)]
        )
        self.action = np.zeros(m.nu, np.float32)

    def observe(self, out: np.ndarray) -> None:
        d = self.data
        b = self.bodies
        # Spatial velocity (rot, lin at the subtree com) of each node's body.
        v = self.ancestry @ (d.cdof * d.qvel[:, None])
        w = v[:, 0:3]
        pos = d.xpos[b]
        r = pos - d.subtree_com[self.roots]
        # Linear velocity at the body origin: lin + ω × r.
        lin = v[:, 3:6] + (w[:, _Y_Z_X] * r[:, _Z_X_Y] - w[:, _Z_X_Y] * r[:, _Y_Z_X])
        np.maximum(lin, -VEL_CLIP, out=lin)
        np.minimum(lin, VEL_CLIP, out=lin)
        out[...] = self.static
        pos[:, 0] -= pos[0, 0]  # x relative to the torso (in f64, as fgrl)
        out[:, 0:3] = pos
        out[:, 3:6] = lin
        out[:, 6:9] = w
        out[:, 9:12] = quat_to_expmap(d.xquat[b])
        q = d.qpos[self.joint_qpos] * (180.0 / math.pi)
        out[:, 16] = (q - self.joint_lo) / self.joint_span * self.has_joint

    # fgrl_client's zero-copy environment interface.
    def reset_into(self, seed: int, out: np.ndarray) -> None:
        self.env.reset(seed=int(seed))
        self.observe(out)

    def step_into(self, actions: np.ndarray, out: np.ndarray):
        self.action[:] = actions[self.actuator_node, 0]
        _, reward, terminated, truncated, _ = self.env.step(self.action)
        self.observe(out)
        return reward, terminated, truncated


# ------------------------------------------------------------ the run's config


class Limbs:
    """The slots' walkers. The time limit is the run's ``env.max_steps``
    (overrides included), which the policy sends in its join reply; a slot's
    walker is rebuilt with it at its next reset when it differs."""

    def __init__(self, slots: int, fixed: Optional[int]):
        self.fixed = fixed
        self.max_steps = fixed or 1000
        self.sim: Optional[Simulator] = None
        self.envs = [WalkerLimbs(self.max_steps) for _ in range(slots)]

    def limit(self) -> int:
        if self.fixed is None and self.sim is not None and self.sim.run_max_steps:
            self.max_steps = self.sim.run_max_steps
            self.sim.stats.info["max_steps"] = self.max_steps
        return self.max_steps


class Slot:
    def __init__(self, owner: Limbs, k: int):
        self.owner, self.k = owner, k

    def reset_into(self, seed, out):
        o = self.owner
        n = o.limit()
        if o.envs[self.k].max_steps != n:
            o.envs[self.k] = WalkerLimbs(n)
        o.envs[self.k].reset_into(seed, out)

    def step_into(self, actions, out):
        return self.owner.envs[self.k].step_into(actions, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id", help="run id (default: $FGRL_RUN_ID, set by fgrl launch)")
    ap.add_argument("--slots", type=int, default=4, help="environment slots (default 4)")
    ap.add_argument("--seat", type=int, help="seat (default: $FGRL_SEAT, or any free external seat)")
    ap.add_argument("--max-steps", type=int, help="episode step limit (default: the run's env.max_steps)")
    ap.add_argument("--join-timeout", type=float, default=30.0, help="seconds to wait for the run (default 30)")
    ap.add_argument("--name", default="gymnasium-walker2d", help="simulator name in the run's messages")
    ap.add_argument(
        "--stats-json",
        default=os.environ.get("FGRL_SIM_STATS_JSON"),
        help="write timing stats here at exit ({seat} and {pid} are replaced; "
        "default $FGRL_SIM_STATS_JSON)",
    )
    ap.add_argument("--print-stats", action="store_true", help="print timing stats to stderr at exit")
    a = ap.parse_args(argv)

    limits = Limbs(a.slots, a.max_steps)
    agent = AgentSpec(morphology=MORPHOLOGY, name=a.name, max_steps=limits.max_steps)
    sim = Simulator(agent, slots=a.slots, run_id=a.run_id, seat=a.seat, join_timeout=a.join_timeout)
    limits.sim = sim
    sim.stats.info.update(
        env="Walker2d-v5", gymnasium=gym.__version__, mujoco=mujoco.__version__, max_steps=limits.max_steps
    )
    slots = [Slot(limits, k) for k in range(a.slots)]
    return sim.run(slots, "gymnasium_walker", a.stats_json, a.print_stats, seat=a.seat)


if __name__ == "__main__":
    sys.exit(main())
