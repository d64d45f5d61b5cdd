"""The evaluation matrix of a policy trained outside dimctrl (Stable-Baselines3) on a task
outside the four shipped ones (:mod:`dimctrl.matrix`)::

    python docs/results/any_task/run_matrix.py HalfCheetah-v5 sb3-sac-HalfCheetah-v5 'halfcheetah-*' --horizon 1

writes ``docs/results/any_task/<task>_h<horizon>.json`` and ``.md`` (10 episodes per cell,
seeds 0-9, OSQP bounded by 1000 iterations per solve).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import dimctrl
from dimctrl import matrix
from dimctrl.atomic import write_text
from dimctrl.evaluate import matching_scenarios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env")
    parser.add_argument("policy", help="a Stable-Baselines3 .zip or a shipped one's name")
    parser.add_argument("scenarios", help="a glob of scenario names")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--settings", default=",".join(matrix.SETTINGS))
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    policy = dimctrl.load_sb3(args.policy)
    scenarios = list(matching_scenarios(args.env, args.scenarios))
    result = matrix.run(
        args.env, policy, scenarios, args.settings.split(","), args.episodes, horizon=args.horizon, progress=print
    )
    stem = Path(__file__).parent / f"{args.env.replace(':', '-')}_h{args.horizon}{args.tag}"
    write_text(stem.with_suffix(".json"), json.dumps(result, indent=1) + "\n")
    title = f"{args.env}, {args.policy} (Stable-Baselines3), horizon {args.horizon}"
    write_text(stem.with_suffix(".md"), matrix.markdown(result, title))
    print(matrix.markdown(result, title))


if __name__ == "__main__":
    main()
