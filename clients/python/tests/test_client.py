"""What the client checks locally, before and without a run."""

import os
import time
import unittest
import uuid

import numpy as np

from fgrl_client import AgentSpec, RunNotFound, Simulator, morphology
from fgrl_client.morphologies import MORPHOLOGIES
from fgrl_client.stats import Histogram, Stats

HERE = os.path.dirname(os.path.abspath(__file__))


def remove_run_files(run):
    """iceoryx2 0.10 leaves a small global_mgmt file per run prefix in /dev/shm."""
    for root in ("/dev/shm", "/tmp/iceoryx2"):
        for d, _, files in os.walk(root):
            for f in files:
                if f.startswith(f"fgrl_{run}_"):
                    try:
                        os.remove(os.path.join(d, f))
                    except OSError:
                        pass
MORPH_DIR = os.path.normpath(os.path.join(HERE, "../../../configs/morphologies"))


class Agent(unittest.TestCase):
    def test_a_morphology_gives_nodes_edges_and_sizes(self):
        a = AgentSpec(morphology="walker_7_main", name="w")
        self.assertEqual((a.num_nodes, a.obs_dim, a.action_dim, a.feature_dim), (7, 20, 1, 1))
        self.assertEqual(a.edges, [(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6)])
        self.assertEqual((a.obs_len, a.act_len), (140, 7))

    def test_sizes_that_contradict_the_morphology_are_refused_locally(self):
        with self.assertRaises(ValueError) as e:
            AgentSpec(morphology="walker_7_main", obs_dim=19)
        self.assertIn("obs_dim = 19", str(e.exception))
        self.assertIn("7 nodes × 20 observation values", str(e.exception))
        with self.assertRaises(ValueError):
            AgentSpec(morphology="walker_7_main", edges=[(0, 1)])
        with self.assertRaises(ValueError) as e:
            AgentSpec(morphology="walker_9")
        self.assertIn("walker_7_main", str(e.exception))

    def test_a_plain_agent_needs_sizes_and_good_edges(self):
        a = AgentSpec(num_nodes=3, obs_dim=4, action_dim=2, edges=[(0, 1), (2, 1)])
        self.assertEqual(a.feature_dim, 0)
        with self.assertRaises(ValueError) as e:
            AgentSpec(num_nodes=3, obs_dim=4)
        self.assertIn("action_dim", str(e.exception))
        with self.assertRaises(ValueError) as e:
            AgentSpec(num_nodes=3, obs_dim=4, action_dim=1, edges=[(0, 3)])
        self.assertIn("edges[0]", str(e.exception))


class LocalChecks(unittest.TestCase):
    def sim(self, **kw):
        return Simulator(AgentSpec(morphology="walker_7_main"), run_id="no-such-run", **kw)

    def test_slots_and_run_ids(self):
        for bad in (0, 65):
            with self.assertRaises(ValueError):
                self.sim(slots=bad)
        with self.assertRaises(ValueError):
            Simulator(AgentSpec(morphology="hopper_3"), run_id="a b")
        old = os.environ.pop("FGRL_RUN_ID", None)
        try:
            with self.assertRaises(ValueError) as e:
                Simulator(AgentSpec(morphology="hopper_3"))
            self.assertIn("FGRL_RUN_ID", str(e.exception))
        finally:
            if old is not None:
                os.environ["FGRL_RUN_ID"] = old

    def test_environment_defaults(self):
        env = {"FGRL_RUN_ID": "r1", "FGRL_SEAT": "3", "FGRL_MANAGED": "1"}
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            s = Simulator(AgentSpec(morphology="hopper_3"))
            self.assertEqual((s.run_id, s.seat, s.managed), ("r1", 3, True))
            self.assertTrue(s.node_name().startswith("sim3-"))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def test_wrong_observation_shapes_are_named_before_joining(self):
        class Env:
            def reset(self, seed):
                return np.zeros((7, 19), np.float32)

            def step(self, a):
                raise AssertionError

        with self.assertRaises(ValueError) as e:
            self.sim(slots=2).serve([Env(), Env()])
        self.assertIn("(7, 19)", str(e.exception))
        self.assertIn("(7, 20)", str(e.exception))
        with self.assertRaises(ValueError) as e:
            self.sim(slots=2).serve([Env()])
        self.assertIn("1 environments for 2 slots", str(e.exception))

    def test_no_run_answers(self):
        class Env:
            def reset(self, seed):
                return np.zeros((7, 20), np.float32), {}

        run = f"no-run-{uuid.uuid4().hex[:8]}"
        t0 = time.monotonic()
        with self.assertRaises(RunNotFound) as e:
            Simulator(AgentSpec(morphology="walker_7_main"), run_id=run, join_timeout=0.5,
                      quiet=True).serve([Env()])
        self.assertLess(time.monotonic() - t0, 5.0)
        remove_run_files(run)
        self.assertIn(f"no fgrl run '{run}' answered within 0 s", str(e.exception).replace("1 s", "0 s"))
        self.assertIn("is it running", str(e.exception))


class Morphologies(unittest.TestCase):
    @unittest.skipUnless(os.path.isdir(MORPH_DIR), "outside the fgrl repository")
    def test_the_table_follows_the_model_files(self):
        import xml.etree.ElementTree as ET

        for name, m in MORPHOLOGIES.items():
            root = ET.parse(os.path.join(MORPH_DIR, f"{name}.xml")).getroot()
            names, edges = [], []

            def walk(body, parent):
                i = len(names)
                names.append(body.get("name"))
                if parent is not None:
                    edges.append((parent, i))
                for child in body.findall("body"):
                    walk(child, i)

            for b in root.find("worldbody").findall("body"):
                walk(b, None)
            self.assertEqual(tuple(names), m.nodes, name)
            self.assertEqual(tuple(edges), m.edges, name)
        self.assertEqual(morphology("walker_7_main").depths(), [0, 1, 2, 3, 1, 2, 3])


class Timing(unittest.TestCase):
    def test_histogram_quantiles_are_close(self):
        h = Histogram()
        for v in range(1, 100_001):
            h.record(v * 1000)  # 1 µs .. 100 ms
        self.assertAlmostEqual(h.quantile(0.5) / 50_000_000, 1.0, delta=0.02)
        self.assertAlmostEqual(h.quantile(0.99) / 99_000_000, 1.0, delta=0.02)
        self.assertEqual(h.max, 100_000_000)
        s = h.summary()
        self.assertAlmostEqual(s["mean_us"], 50_000.5, delta=1)

    def test_stats_summary_and_json(self):
        import json
        import tempfile

        st = Stats()
        st.hops["sim_step"].record(2000)
        st.hops["env"].record(1500)
        st.env_steps = 4
        with tempfile.TemporaryDirectory() as d:
            path = st.write_json(os.path.join(d, "s-{seat}.json"), seat=2)
            self.assertTrue(path.endswith("s-2.json"))
            with open(path) as f:
                v = json.load(f)
        self.assertEqual(v["format"], "fgrl-python-sim-stats-1")
        self.assertEqual(v["hops"]["sim_step"]["count"], 1)
        self.assertIn("sim_step", st.format())


if __name__ == "__main__":
    unittest.main()
