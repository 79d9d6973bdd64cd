"""Small Gymnasium envs for the tests of d2q's gym: bridge (envs/tests/gym_bridge.rs, cli/tests/cli.rs).

`gym:d2q_test_envs:<Name>-v0` imports this module (it must be on sys.path or PYTHONPATH), which
registers the envs below.
"""

import gymnasium
import numpy as np


class Raising(gymnasium.Env):
    """Raises in `reset` or in `step`, as a broken user env would."""

    def __init__(self, fail_in="step"):
        self.fail_in = fail_in
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        if self.fail_in == "reset":
            raise RuntimeError("reset failed on purpose")
        return np.zeros(2, np.float32), {}

    def step(self, action):
        if self.fail_in == "step":
            raise ValueError(f"step failed on purpose with action {action.tolist()}")
        return np.zeros(2, np.float32), 0.0, False, False, {}


class Shaped(gymnasium.Env):
    """Matrix-shaped float64 spaces, a reward and an info dict that echo the action, and
    termination once the action's sum exceeds 1."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2, 2), np.float64)
        self.action_space = gymnasium.spaces.Box(np.array([[-1.0, -2.0]]), np.array([[1.0, 3.0]]), (1, 2), np.float64)
        self.seed_seen = None

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.seed_seen = seed
        return self.np_random.uniform(-1.0, 1.0, (2, 2)), {"ignored": 1.0}

    def step(self, action):
        assert action.shape == (1, 2) and action.dtype == np.float64, (action.shape, action.dtype)
        obs = np.array([[action[0, 0], action[0, 1]], [action.sum(), 7.0]])
        info = {
            "first": np.float32(action[0, 0]),
            "count": 3,
            "flag": np.bool_(True),
            "one_element": np.array([2.5]),
            "nested": {"second": float(action[0, 1])},
            "text": "not a number",
            "vector": np.array([1.0, 2.0]),
        }
        return obs, float(action.sum()), bool(action.sum() > 1.0), False, info


gymnasium.register(id="Raising-v0", entry_point=Raising)
gymnasium.register(id="Shaped-v0", entry_point=Shaped, max_episode_steps=5)
