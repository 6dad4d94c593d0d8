#!/usr/bin/env python3
"""Which nodes does a clustering policy get wrong, and what are their edges?

Evaluates RUN_DIR's best parameters on EPISODES single-episode evaluations
(`fgrl eval RUN --episodes 1 --seed K --trajectory F`, K = 1..EPISODES: the
graph is the run's, only the initial labels differ) and prints the success
rate, how many nodes the failed episodes end wrong (a node is wrong when its
label is not its community's majority label), the nodes most often wrong,
the nodes whose edges do not single out their own community (no edge
inside it, or at least as many into another one), and the task's reward
before the solving bonus, -(L_cut + L_orth), of the communities against the
communities with one such node moved to a community it has an edge into:
is the reward's optimum the communities, or do such nodes mislead it?

    scripts/clustering-errors.py RUN_DIR [EPISODES]   (FGRL=path/to/fgrl)
"""
import collections
import math
import sys

import clustering_trajectories


def main():
    run = sys.argv[1]
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 100
    wrong_count = collections.Counter()
    wrong_per_failure = collections.Counter()
    solved = 0
    header = None
    for lines in clustering_trajectories.episodes(run, episodes):
        header, last = lines[0], lines[-1]
        communities = header["levels"][1]["children"]
        labels = [int(x) for x in last["qpos"]]
        if last["terminated"]:
            solved += 1
            continue
        majority = clustering_trajectories.majority_labels(labels, communities)
        wrong = [n for c, members in enumerate(communities) for n in members if labels[n] != majority[c]]
        wrong_per_failure[len(wrong)] += 1
        wrong_count.update(wrong)
    communities = header["levels"][1]["children"]
    community = {n: c for c, members in enumerate(communities) for n in members}
    edges = [collections.Counter() for _ in community]
    for a, b in header["levels"][0]["edges"]:
        edges[a][community[b]] += 1
        edges[b][community[a]] += 1
    failed = episodes - solved
    print(f"{run}: solved {solved} of {episodes} episodes ({100 * solved / episodes:.0f} %)")
    print("nodes wrong at the end of a failed episode (count: episodes):",
          dict(sorted(wrong_per_failure.items())))
    print("nodes most often wrong (node: share of failed episodes, its edges by community):")
    for n, c in wrong_count.most_common(10):
        print(f"  {n} (community {community[n]}): {100 * c / max(failed, 1):.0f} %, edges {dict(edges[n])}")
    weak = [n for n in sorted(community)
            if any(c != community[n] and v >= edges[n][community[n]] for c, v in edges[n].items())
            or edges[n][community[n]] == 0]
    print("nodes whose edges do not single out their community:",
          ", ".join(f"{n} {dict(edges[n])} (own {community[n]})" for n in weak))
    edge_list = header["levels"][0]["edges"]
    cut_by_volume = header["env_config"].get("cut_denominator") == "volume"
    truth = [community[n] for n in sorted(community)]
    base = reward(truth, edge_list, len(communities), cut_by_volume)
    print(f"reward before the bonus, -(L_cut + L_orth), of the communities: {base:.4f}; with one node moved:")
    for n in weak:
        for c in sorted(c for c in edges[n] if c != community[n]):
            moved = list(truth)
            moved[n] = c
            r = reward(moved, edge_list, len(communities), cut_by_volume)
            print(f"  node {n} to community {c}: {r:.4f} ({r - base:+.4f})")


def reward(labels, edge_list, beta, cut_by_volume):
    """-(L_cut + L_orth) of a labelling, as sim/src/clustering.rs defines it."""
    degree = collections.Counter()
    for a, b in edge_list:
        degree[a] += 1
        degree[b] += 1
    weight = {(a, b): 1 / math.sqrt(degree[a] * degree[b]) for a, b in edge_list}
    inside = sum(2 * w for (a, b), w in weight.items() if labels[a] == labels[b])
    denominator = sum(degree.values()) if cut_by_volume else sum(2 * w for w in weight.values())
    l_cut = -inside / denominator
    sizes = collections.Counter(labels)
    counts = [sizes.get(k, 0) for k in range(beta)]
    norm = math.sqrt(sum(x * x for x in counts))
    l_orth = math.sqrt(sum((x / norm - 1 / math.sqrt(beta)) ** 2 for x in counts))
    return -(l_cut + l_orth)


if __name__ == "__main__":
    main()
