#!/usr/bin/env python3
"""Do a clustering policy's labels come through its goals?

Evaluates RUN_DIR's best parameters on EPISODES single-episode evaluations
(`fgrl eval RUN --episodes 1 --seed K --trajectory F`, K = 1..EPISODES: the
graph is the run's, only the initial labels differ) and prints:
- how many episodes were solved, and how many distinct final labellings
  (community -> label maps) the solved ones ended in;
- the share of node-steps at which a worker's goal (argmax) names the label
  it has after the step;
- the share of communities whose goal from the manager (argmax, at the last
  step) names the community's final majority label, and in how many
  episodes the manager's goals are a permutation of the labels.

    scripts/clustering-goals.py RUN_DIR [EPISODES]   (FGRL=path/to/fgrl)
"""
import collections
import sys

import clustering_trajectories


def argmax(v):
    return max(range(len(v)), key=lambda i: v[i])


def main():
    run = sys.argv[1]
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    labellings = collections.Counter()
    solved = followed = node_steps = named = communities_seen = permutations = 0
    for lines in clustering_trajectories.episodes(run, episodes):
        communities = lines[0]["levels"][1]["children"]
        steps = lines[1:]
        # A step's goals chose its actions; the next record holds the labels after them.
        for before, after in zip(steps, steps[1:]):
            labels = after["qpos"]
            followed += sum(argmax(g) == int(labels[n]) for n, g in enumerate(before["goals"][0]))
            node_steps += len(labels)
        last = steps[-1]
        labels = [int(x) for x in last["qpos"]]
        majority = clustering_trajectories.majority_labels(labels, communities)
        asked = [argmax(g) for g in last["goals"][1]]
        named += sum(a == m for a, m in zip(asked, majority))
        communities_seen += len(communities)
        permutations += len(set(asked)) == len(asked)
        if last["terminated"]:
            solved += 1
            labellings[tuple(majority)] += 1
    print(f"{run}: solved {solved} of {episodes} episodes, in {len(labellings)} distinct final labelling(s)")
    if node_steps:
        print(f"  worker goal names the next label: {followed / node_steps:.2f} of {node_steps} node-steps")
    print(f"  manager goal names the community's final label: {named / communities_seen:.2f} of "
          f"{communities_seen} communities; manager goals a permutation in {permutations} episodes")


if __name__ == "__main__":
    main()
