#!/usr/bin/env python3
"""Which nodes does a clustering policy get wrong, and what are their edges?

Evaluates RUN_DIR's best parameters on EPISODES single-episode evaluations
(`fgrl eval RUN --episodes 1 --seed K --trajectory F`, K = 1..EPISODES: the
graph is the run's, only the initial labels differ) and prints the success
rate, how many nodes the failed episodes end wrong (a node is wrong when its
label is not its community's majority label), the nodes most often wrong,
and the nodes whose edges do not single out their own community (no edge
inside it, or at least as many into another one).

    scripts/clustering-errors.py RUN_DIR [EPISODES]   (FGRL=path/to/fgrl)
"""
import collections
import json
import os
import subprocess
import sys
import tempfile


def main():
    run = sys.argv[1]
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 100
    fgrl = os.environ.get("FGRL", "target/release/fgrl")
    wrong_count = collections.Counter()
    wrong_per_failure = collections.Counter()
    solved = 0
    header = None
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(1, episodes + 1):
            path = os.path.join(tmp, f"{k}.jsonl")
            subprocess.run(
                [fgrl, "eval", run, "--episodes", "1", "--seed", str(k), "--trajectory", path],
                check=True, capture_output=True,
            )
            lines = [json.loads(line) for line in open(path)]
            header, last = lines[0], lines[-1]
            communities = header["levels"][1]["children"]
            labels = [int(x) for x in last["qpos"]]
            if last["terminated"]:
                solved += 1
                continue
            majority = [collections.Counter(labels[n] for n in c).most_common(1)[0][0] for c in communities]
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


if __name__ == "__main__":
    main()
