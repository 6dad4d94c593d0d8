"""The Gymnasium Walker2d-v5 example's per-limb observations and actions
(skipped where gymnasium / mujoco are not installed)."""

import math
import os
import sys
import unittest

import numpy as np

try:
    import gymnasium as gym
    import mujoco
except ImportError:  # pragma: no cover
    gym = None

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))


def expmap_reference(q):
    """fgrl's quat_to_expmap (sim/src/mujoco/env.rs), scalar."""
    v = q[1:4]
    s = math.sqrt(sum(x * x for x in v))
    theta = (2.0 * math.atan2(s, q[0]) + 2 * math.pi) % (2 * math.pi)
    sign = 1.0
    if theta > math.pi:
        theta, sign = 2 * math.pi - theta, -1.0
    k = sign * theta / (s + float(np.finfo(np.float32).eps))
    return [x * k for x in v]


@unittest.skipIf(gym is None, "gymnasium / mujoco not installed")
class Walker(unittest.TestCase):
    def setUp(self):
        import gymnasium_walker as gw

        self.gw = gw
        self.w = gw.WalkerLimbs(max_steps=30)

    def test_static_columns(self):
        out = np.zeros((7, 20), np.float32)
        self.w.reset_into(5, out)
        types = out[:, 12:16].argmax(axis=1).tolist()
        self.assertEqual(types, [0, 1, 2, 3, 1, 2, 3])
        self.assertTrue(np.all(out[:, 12:16].sum(axis=1) == 1))
        self.assertEqual(out[:, 19].tolist(), [0, 1, 2, 3, 1, 2, 3])
        self.assertTrue(np.all(out[0, 16:19] == 0))
        # thigh and leg −150°..0°, foot ±45°.
        np.testing.assert_allclose(out[1, 17:19], [30 / 360, 180 / 360], rtol=1e-6)
        np.testing.assert_allclose(out[3, 17:19], [135 / 360, 225 / 360], rtol=1e-6)
        self.assertEqual(out[0, 0], 0.0)  # x relative to the torso

    def test_velocities_are_the_body_jacobians_times_qvel(self):
        out = np.zeros((7, 20), np.float32)
        self.w.reset_into(1, out)
        m, d = self.w.env.unwrapped.model, self.w.data
        d.qvel[:] = np.random.default_rng(0).normal(size=m.nv)
        mujoco.mj_forward(m, d)
        self.w.observe(out)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for k, b in enumerate(self.w.bodies):
            mujoco.mj_jacBody(m, d, jp, jr, b)
            np.testing.assert_allclose(out[k, 3:6], np.clip(jp @ d.qvel, -10, 10), atol=1e-5)
            np.testing.assert_allclose(out[k, 6:9], jr @ d.qvel, atol=1e-5)
            np.testing.assert_allclose(out[k, 9:12], expmap_reference(d.xquat[b]), atol=1e-6)
            np.testing.assert_allclose(out[k, 1:3], d.xpos[b][1:3], atol=1e-6)
            self.assertAlmostEqual(out[k, 0], d.xpos[b][0] - d.xpos[self.w.bodies[0]][0], places=6)

    def test_expmap_matches_the_reference_on_any_quaternion(self):
        q = np.random.default_rng(1).normal(size=(200, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q[:3] = [[1, 0, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0]]
        got = self.gw.quat_to_expmap(q)
        for row, want in zip(got, map(expmap_reference, q)):
            np.testing.assert_allclose(row, want, atol=1e-9)

    def test_actions_reward_and_ends_are_gymnasium_s(self):
        ref = gym.make("Walker2d-v5", max_episode_steps=30, disable_env_checker=True)
        ref.reset(seed=7)
        out = np.zeros((7, 20), np.float32)
        self.w.reset_into(7, out)
        # Node order torso, left1-3 (thigh_left, leg_left, foot_left), right1-3 (thigh, leg, foot);
        # Gymnasium's actuators: thigh, leg, foot, thigh_left, leg_left, foot_left.
        self.assertEqual(self.w.actuator_node.tolist(), [4, 5, 6, 1, 2, 3])
        rng = np.random.default_rng(2)
        for t in range(30):
            acts = rng.uniform(-1, 1, size=(7, 1)).astype(np.float32)
            r, term, trunc = self.w.step_into(acts, out)
            _, r2, term2, trunc2, _ = ref.step(acts[[4, 5, 6, 1, 2, 3], 0])
            self.assertEqual((r, term, trunc), (r2, term2, trunc2))
            if term or trunc:
                break
        self.assertTrue(term or trunc)


if __name__ == "__main__":
    unittest.main()
