"""Gymnasium's side of the native MuJoCo parity tests (envs/tests/mujoco_parity.rs).

Reads one JSON request on stdin and writes one JSON answer on stdout:

- {"mode": "trajectory", "env": ID, "segments": [{"qpos": [...], "qvel": [...], "actions": [[...], ...]}]}
  For each segment: reset, set_state(qpos, qvel), then step the actions until terminated or
  truncated. Answers {"segments": [{"obs0": [...], "steps": [[obs, reward, terminated, truncated], ...]}]}.
- {"mode": "random_stats", "env": ID, "episodes": N, "seed": S}
  N episodes of uniformly random actions (action_space.sample()), the first reset seeded with S.
  Answers {"lengths": [...], "returns": [...]}.
"""

import json
import sys

import gymnasium as gym
import numpy as np


def trajectory(env, segments):
    out = []
    for segment in segments:
        env.reset(seed=0)
        env.unwrapped.set_state(np.array(segment["qpos"]), np.array(segment["qvel"]))
        obs0 = env.unwrapped._get_obs()
        steps = []
        for action in segment["actions"]:
            obs, reward, terminated, truncated, _ = env.step(np.array(action, dtype=np.float64))
            steps.append([np.asarray(obs, dtype=np.float64).tolist(), float(reward), bool(terminated), bool(truncated)])
            if terminated or truncated:
                break
        out.append({"obs0": np.asarray(obs0, dtype=np.float64).tolist(), "steps": steps})
    return {"segments": out}


def random_stats(env, episodes, seed):
    env.action_space.seed(seed)
    lengths, returns = [], []
    for episode in range(episodes):
        env.reset(seed=seed if episode == 0 else None)
        length, ret, done = 0, 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            length += 1
            ret += float(reward)
            done = terminated or truncated
        lengths.append(length)
        returns.append(ret)
    return {"lengths": lengths, "returns": returns}


def main():
    request = json.load(sys.stdin)
    env = gym.make(request["env"])
    if request["mode"] == "trajectory":
        answer = trajectory(env, request["segments"])
    else:
        answer = random_stats(env, request["episodes"], request["seed"])
    json.dump(answer, sys.stdout)


if __name__ == "__main__":
    main()
