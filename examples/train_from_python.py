"""Train, extend, evaluate, read and act with a RAMU run from Python (a notebook works the same way).

    python examples/train_from_python.py --out runs/from_python [--steps 3000]

The cost risk is a user-defined distortion g(u) = sqrt(u), built and checked by ramu_ref exactly as the
tabular side takes it, and used by the deep learner through the same ramu_ref functions. Every knob
below is a RunConfig field (deep/config.py holds their defaults: the paper's); the defaults here are
a tiny quick run (narrow networks, short episodes), not the paper's scale.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

import numpy as np

import ramu_ref
from deep import envs
from deep.config import EvalSettings, RunConfig, register_distortion
from deep.run.evaluate import evaluate, load_actor, run_episode, test_perturbation
from deep.run.train import train
from deep.studies.report import read_evaluation

# A concave distortion (a coherent risk measure): ramu_ref checks g(0) = 0, g(1) = 1, monotonicity and
# concavity on a grid, and RunConfig refuses a non-concave g for RAMU's risk, as the tabular side does.
SQRT = ramu_ref.distortion(np.sqrt, "sqrt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="run directory (new or empty)")
    parser.add_argument("--steps", type=int, default=400, help="environment steps before the extension")
    args = parser.parse_args()

    # 1. Configure: the algorithm, the risk measures (a spec string or a ramu_ref.Distortion), the knobs.
    config = RunConfig(
        "cartpole_swingup", algo="ramu", risk_reward="wang:0.75", risk_cost=SQRT, steps=args.steps,
        initial_steps=args.steps // 2, block=args.steps // 4, checkpoint_every=args.steps // 4, episode_steps=100,
        hidden=32, batch_size=32, action_samples=8, threads=1,
    ).validate()  # fmt: skip
    print("risk_cost recorded as", config.risk_cost)  # "user:sqrt"

    # 2. Train; the returned Run holds the learner, e.g. the sample weights of the cost risk measure.
    run = train(config, args.out, progress=False)
    print("cost-risk sample weights:", run.learner.risk_weights[1][0].tolist())

    # 3. Extend the run from its final checkpoint (another process would first call
    #    register_distortion(SQRT): a registered g lives in its process; config.json records its name and
    #    a fingerprint of its values, so that a resume with another g under that name is refused).
    register_distortion(SQRT)
    longer = dataclasses.replace(RunConfig.load(args.out), steps=args.steps + args.steps // 4)
    train(longer, args.out, resume=True, progress=False)

    # 4. Evaluate on a few test pole lengths and read the results back.
    csv_path = evaluate(args.out, EvalSettings(episodes=1, grid=3, max_steps=100), progress=False)
    for value, reward, cost in read_evaluation(csv_path):
        print(f"pole length {value:.3f}: reward {reward:6.1f}, cost {cost:4.0f}")
    # 5. Act with the trained policy yourself: the evaluation's own pieces, on a heavier pole.
    config, actor, step = load_actor(args.out)  # policy.pt, checked against config.json
    test = test_perturbation(config.task, EvalSettings(parameter="pole_mass", low=0.05, high=0.2))
    env = envs.make(config.task, perturbation=test.at(0.2))
    obs, _ = env.reset(seed=0)
    action = actor.act(obs[None], deterministic=True)[0]  # a batch of one observation -> one action
    reward, cost, length = run_episode(env, actor, seed=0, max_steps=100, deterministic=True)
    print(f"policy of step {step}, first action {float(action[0]):+.3f}; "
          f"pole mass {test.at(0.2)['pole_mass']:.3f}: reward {reward:6.1f}, cost {cost:4.0f} in {length} steps")
    with open(Path(args.out) / "episodes.csv", newline="") as f:
        episodes = list(csv.DictReader(f))
    print(f"{len(episodes)} training episodes, last reward {float(episodes[-1]['reward']):.1f}")


if __name__ == "__main__":
    main()
