"""One Stable-Baselines3 2.9.2 TD3 (or, with `--algo sac`, SAC) run under d2q's protocol, written as a d2q run directory.

TD3's settings are d2q's TD3 defaults (the D2Q paper's): 400-300 networks, Adam 1e-3, batch 100,
tau 0.005, gamma 0.99, exploration N(0, 0.1), target smoothing N(0, 0.2) clipped at 0.5, policy
delay 2. SAC's are SB3's SAC defaults, which are d2q's SAC defaults: 256-256 networks, Adam 3e-4,
batch 256, tau 0.005, gamma 0.99, ent_coef "auto", target entropy -act_dim. Both: one update per
env step after `start_steps` uniformly random steps, buffer 1e6, one torch thread. Evaluation as d2q's trainer does it: before training and every `eval_every` steps, the
deterministic policy for `eval_episodes` episodes on a separate env whose first reset is seeded
`seed + 100`; the return's std is the population std.

The run directory gets `config.toml` (algo = "sb3-td3" or "sb3-sac"; `d2q report` and `d2q plot` read it like
any run) and `eval.csv` (step,return_mean,return_std,length_mean). A finished run (its last row at
`steps`) is left alone; an unfinished one is trained again from the start.

    benches/.venv-sb3/bin/python benches/sb3_td3_run.py --env InvertedDoublePendulum-v5 --seed 0 \
        --steps 25000 --run-dir sweeps/sb3/InvertedDoublePendulum-v5-seed0

Run through `benches/sb3_td3_sweep.sh`, which makes the venv and runs many seeds two at a time.
"""

import argparse
import os
import sys

import numpy as np
import torch
import gymnasium as gym
import stable_baselines3
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

AGENTS = {
    "td3": dict(hidden=[400, 300], lr=1e-3, batch_size=100, buffer_size=1_000_000, gamma=0.99, tau=0.005,
                exploration_noise=0.1, policy_noise=0.2, noise_clip=0.5, policy_delay=2),
    "sac": dict(hidden=[256, 256], lr=3e-4, batch_size=256, buffer_size=1_000_000, gamma=0.99, tau=0.005,
                exploration_noise=0.0, ent_coef="auto", target_entropy="auto"),
}


def evaluate(model, env, episodes, seed):
    returns, lengths = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        ret, length, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            length += 1
            done = terminated or truncated
        returns.append(ret)
        lengths.append(length)
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(lengths))


class EvalEvery(BaseCallback):
    """Appends an evaluation row to eval.csv every `every` env steps."""

    def __init__(self, env, every, episodes, seed, out):
        super().__init__()
        self.env, self.every, self.episodes, self.seed, self.out = env, every, episodes, seed, out

    def _on_step(self):
        if self.num_timesteps % self.every == 0:
            self.out.write_row(self.num_timesteps, evaluate(self.model, self.env, self.episodes, self.seed))
        return True


class EvalCsv:
    def __init__(self, path):
        self.path = path
        self.file = open(path, "w")
        self.file.write("step,return_mean,return_std,length_mean\n")
        self.file.flush()

    def write_row(self, step, row):
        self.file.write(f"{step},{row[0]},{row[1]},{row[2]}\n")
        self.file.flush()


def config_toml(args):
    agent = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in AGENTS[args.algo].items())
    return (
        f'# Stable-Baselines3 {stable_baselines3.__version__} {args.algo.upper()} (torch {torch.__version__}, gymnasium {gym.__version__}),\n'
        f"# trained by benches/sb3_td3_run.py under d2q's protocol.\n"
        f'algo = "sb3-{args.algo}"\nenv = "{args.env}"\nsteps = {args.steps}\nseed = {args.seed}\n'
        f"start_steps = {args.start_steps}\neval_every = {args.eval_every}\neval_episodes = {args.eval_episodes}\n"
        f"threads = 1\n\n[agent]\n{agent}\nprecision = \"f32\"\n"
    )


def finished(run_dir, steps):
    try:
        with open(os.path.join(run_dir, "eval.csv")) as f:
            rows = [line for line in f.read().splitlines()[1:] if line.strip()]
        return bool(rows) and int(rows[-1].split(",")[0]) == steps
    except (OSError, ValueError):
        return False


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=sorted(AGENTS), default="td3")
    p.add_argument("--env", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--start-steps", type=int, default=10_000)
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--run-dir", required=True)
    args = p.parse_args()
    if finished(args.run_dir, args.steps):
        print(f"{args.run_dir}: finished, skipped", file=sys.stderr)
        return
    os.makedirs(args.run_dir, exist_ok=True)
    with open(os.path.join(args.run_dir, "config.toml"), "w") as f:
        f.write(config_toml(args))

    torch.set_num_threads(1)
    env, eval_env = gym.make(args.env), gym.make(args.env)
    n = env.action_space.shape[0]
    a = AGENTS[args.algo]
    shared = dict(learning_rate=a["lr"], buffer_size=a["buffer_size"], learning_starts=args.start_steps, batch_size=a["batch_size"],
                  tau=a["tau"], gamma=a["gamma"], train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=a["hidden"]),
                  device="cpu", seed=args.seed)
    if args.algo == "td3":
        model = TD3("MlpPolicy", env, policy_delay=a["policy_delay"], target_policy_noise=a["policy_noise"],
                    target_noise_clip=a["noise_clip"], action_noise=NormalActionNoise(np.zeros(n), a["exploration_noise"] * np.ones(n)),
                    **shared)
    else:
        model = SAC("MlpPolicy", env, ent_coef=a["ent_coef"], target_entropy=a["target_entropy"], **shared)
    out = EvalCsv(os.path.join(args.run_dir, "eval.csv"))
    eval_seed = args.seed + 100
    out.write_row(0, evaluate(model, eval_env, args.eval_episodes, eval_seed))
    model.learn(total_timesteps=args.steps, callback=EvalEvery(eval_env, args.eval_every, args.eval_episodes, eval_seed, out))
    if args.steps % args.eval_every != 0:
        out.write_row(args.steps, evaluate(model, eval_env, args.eval_episodes, eval_seed))


if __name__ == "__main__":
    main()
