"""fgrl's MuJoCo morphologies (``configs/morphologies/*.xml``), as agents.

A simulator that declares ``morphology="walker_7_main"`` must have the same
nodes and sizes as fgrl's own environment of that name: one node per body in
MuJoCo's body order (torso first), edges along the body tree, 20 observation
values per node (the 19-value limb state, then the node's graph distance from
the torso as its one static feature) and one action value per node (the
torso's is ignored). See ``sim/src/mujoco/mod.rs`` for the meaning of each
column; ``tests/test_morphologies.py`` checks this table against the XML files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

#: Per-limb state values (``LIMB_STATE_DIM``).
LIMB_STATE_DIM = 19
#: Observation values per node: the limb state plus the graph distance (``OBS_DIM``).
OBS_DIM = LIMB_STATE_DIM + 1


@dataclass(frozen=True)
class Morphology:
    """Nodes, edges and sizes of one of fgrl's morphologies."""

    name: str
    nodes: Tuple[str, ...]
    edges: Tuple[Tuple[int, int], ...]
    obs_dim: int = OBS_DIM
    state_dim: int = LIMB_STATE_DIM
    action_dim: int = 1
    feature_dim: int = 1

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    def depths(self) -> List[int]:
        """Graph distance of each node from node 0 along the tree."""
        d = [0] * self.num_nodes
        for i, j in self.edges:  # parents come before children
            d[j] = d[i] + 1
        return d


def _chain(*legs: Tuple[str, ...]) -> Tuple[Tuple[str, ...], Tuple[Tuple[int, int], ...]]:
    nodes = ["torso"]
    edges = []
    for leg in legs:
        parent = 0
        for body in leg:
            nodes.append(body)
            edges.append((parent, len(nodes) - 1))
            parent = len(nodes) - 1
    return tuple(nodes), tuple(edges)


MORPHOLOGIES: Dict[str, Morphology] = {
    name: Morphology(name, *tree)
    for name, tree in {
        "walker_7_main": _chain(("left1", "left2", "left3"), ("right1", "right2", "right3")),
        "cheetah_7_full": _chain(("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot")),
        "hopper_5": _chain(("thigh", "leg", "lower_leg", "foot")),
        "hopper_3": _chain(("thigh", "foot")),
        "humanoid_2d_9_full": _chain(
            ("right_thigh", "right_shin"),
            ("left_thigh", "left_shin"),
            ("right_upper_arm", "right_lower_arm"),
            ("left_upper_arm", "left_lower_arm"),
        ),
    }.items()
}


def morphology(name: str) -> Morphology:
    """The morphology ``name``; ValueError naming the known ones otherwise."""
    try:
        return MORPHOLOGIES[name]
    except KeyError:
        raise ValueError(
            f"morphology {name!r}: not an fgrl morphology ({', '.join(MORPHOLOGIES)})"
        ) from None
