"""What the clustering analysis scripts share: single-episode evaluations of
a run's best parameters, read from their trajectory files, and the majority
label of each community. Imported by clustering-errors.py and
clustering-goals.py (not a script of its own)."""
import collections
import json
import os
import subprocess
import tempfile


def episodes(run, count):
    """Yields the records of `fgrl eval RUN --episodes 1 --seed K
    --trajectory F` for K = 1..count (header first, then one per step): the
    graph is the run's, only the initial labels differ. FGRL names the
    binary (default target/release/fgrl)."""
    fgrl = os.environ.get("FGRL", "target/release/fgrl")
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(1, count + 1):
            path = os.path.join(tmp, f"{k}.jsonl")
            subprocess.run(
                [fgrl, "eval", run, "--episodes", "1", "--seed", str(k), "--trajectory", path],
                check=True, capture_output=True,
            )
            with open(path) as f:
                yield [json.loads(line) for line in f]


def majority_labels(labels, communities):
    """The most common label of each community's nodes."""
    return [collections.Counter(labels[n] for n in c).most_common(1)[0][0] for c in communities]
