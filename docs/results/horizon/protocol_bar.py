"""The adaptation bar of both protocols, from a ``dimctrl evaluate --fresh`` JSON.

For each scenario: the share of the nominal return the scenario costs the pretrained policy,
the mean recovery of the gain correction, the controller and its ceiling with the
identification kept and with a fresh controller per episode, and whether the controller's
mean recovery is at least the gain correction's minus 0.05 and at least -0.05 (a scenario
costing under 5% exempt); where it is not, the paired mean difference to the gain correction
with its 95% t half-width. A cell of at least 20 episodes whose means miss still passes as
``within`` where both 95% intervals reach the bar: that of the paired difference to the gain
correction above -0.05, and that of the controller's own recovery above -0.05 (the rule for
Hopper, whose spread makes 10 episodes too few to tell). Reacher is scored by the distance to
the target.

    python docs/results/horizon/protocol_bar.py docs/results/horizon/protocols_Hopper-v5.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dimctrl.stats import mean_ci

TOLERANCE = 0.05
"""How far below the gain correction (and below zero) the mean recovery may lie."""
EXEMPT = 0.05
"""Scenarios costing the pretrained policy less than this share are exempt."""
WIDE = 20
"""Episodes from which a cell whose means miss may pass by its intervals."""


def table(result: dict, controller: str = "h-mpc", ceiling: str = "h-oracle") -> str:
    """The markdown table of one evaluation."""
    key = "distance_returns" if result["env_id"].startswith("Reacher") else "returns"
    nominal = result["nominal"]
    base = float(np.mean(nominal["none"][key]))
    shown = ["none", "gain", controller, ceiling]
    share = ", ".join(
        f"{c} {np.mean(nominal[c][key]):.2f} ({(np.mean(nominal[c][key]) - base) / abs(base):+.1%})" for c in shown
    )
    columns = ["gain", controller, ceiling, f"{controller}@fresh", f"{ceiling}@fresh"]
    lines = [
        f"nominal robot: {share}",
        f"| scenario | loss | {' | '.join(columns)} | kept: >= gain - {TOLERANCE} and >= -{TOLERANCE} | fresh: same |",
        "|" + "---|" * (len(columns) + 4),
    ]
    for name, cells in result["scenarios"].items():
        alone = np.array(cells["none"][key])
        loss = (base - alone.mean()) / abs(base)
        recovery = {c: _recovery(cells[c][key], alone, base) for c in cells}
        shown_cells = [f"{recovery[c].mean():+.2f}" if c in cells else "-" for c in columns]
        verdicts = []
        for column in (controller, f"{controller}@fresh"):
            if column not in cells:
                verdicts.append("-")
            elif loss < EXEMPT:
                verdicts.append("exempt")
            else:
                mine, gain = recovery[column], recovery["gain"]
                if mine.mean() >= gain.mean() - TOLERANCE and mine.mean() >= -TOLERANCE:
                    verdicts.append("yes")
                else:
                    diff = mine - gain
                    width, own = mean_ci(diff)[1], mean_ci(mine)[1]
                    reaches = diff.mean() + width >= -TOLERANCE and mine.mean() + own >= -TOLERANCE
                    word = "within" if len(diff) >= WIDE and reaches else "no"
                    verdicts.append(f"{word} ({diff.mean():+.2f}±{width:.2f})")
        lines.append(f"| {name} | {loss:.0%} | {' | '.join(shown_cells)} | {' | '.join(verdicts)} |")
    return "\n".join(lines)


def _recovery(returns: list[float], alone: np.ndarray, base: float) -> np.ndarray:
    """Per start, the share of the pretrained policy's loss recovered (paired by start)."""
    cost = base - alone.mean()
    return (np.array(returns) - alone) / cost if cost != 0 else np.zeros(len(returns))  # a robot costing nothing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", type=Path, nargs="+", help="dimctrl evaluate --fresh results")
    parser.add_argument("--controller", default="h-mpc")
    parser.add_argument("--ceiling", default="h-oracle")
    args = parser.parse_args()
    for path in args.json:
        result = json.loads(path.read_text())
        print(f"### {result['env_id']}\n{table(result, args.controller, args.ceiling)}\n")


if __name__ == "__main__":
    main()
