"""The pusher with the automatic HyPE loop.

    python -m experiments.pusher [--perception {state,pixels}] [the options of experiments.breakout]

``--perception state`` (default, the paper's setting): objects are the state
vector's (row, col) slices, discovery is skipped and the loop starts from
pairs (primitive actions -> gripper -> block; the reward hypothesis of
Sec. IV.A is proposed and logged). ``--perception pixels``: the full loop from
rendered frames, objects found by discovery.

Writes the same artifacts as :mod:`experiments.breakout` (metrics.jsonl,
stages/, hierarchy/, learning_curve.png, objects.png, policy.gif, results.md,
results.json). The test score is the success rate (block reaches the target
within the 300-step horizon) of the best top option, in [0, 1].
"""

from __future__ import annotations

from experiments.breakout import configure, parser, run_seeds
from hypejax import presets

ENV = "pusher"
SCORE_METRIC = "success rate"


def main(argv: list[str] | None = None) -> dict:
    ap = parser(__doc__, ENV)
    ap.add_argument("--perception", choices=("state", "pixels"), default="state",
                    help="objects from the state vector (the paper's setting) or from rendered frames")
    args = ap.parse_args(argv)
    make = presets.quick if args.quick else presets.full
    config, out = configure(ap, args, ENV if args.perception == "state" else f"{ENV}-pixels",
                            make("pusher", args.perception))
    if args.print_config:
        print(config)
        return {"config": config}
    games = args.test_games or (8 if args.quick else 100)
    method = "HyPE" if args.perception == "state" else "HyPE-pixels"
    return run_seeds(args, ENV, method, config, SCORE_METRIC, games, 300,
                          f"HyPE on the pusher ({args.perception})", out)


if __name__ == "__main__":
    main()
