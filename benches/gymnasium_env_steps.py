"""Env steps per second of Gymnasium's own envs, measured as benches/envs.rs measures the native
ones: uniformly random actions drawn before the timed loop, a reset whenever an episode ends.

    .venv/bin/python benches/gymnasium_env_steps.py [STEPS]
"""

import sys
import time

import gymnasium as gym
import numpy as np

ENVS = ["Pendulum-v1", "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "InvertedDoublePendulum-v5", "InvertedPendulum-v5", "Reacher-v5", "Walker2d-v5"]


def steps_per_second(env_id, steps):
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(1024, *low.shape)).astype(np.float32)
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[k % len(actions)])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main():
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    for env_id in ENVS:
        print(f"{env_id:28s} {steps_per_second(env_id, steps):10.0f} steps/s")


if __name__ == "__main__":
    main()
