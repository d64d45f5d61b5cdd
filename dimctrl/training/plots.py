"""Plots of training runs (matplotlib, written without a display)."""

from __future__ import annotations

import io
from pathlib import Path

from dimctrl import atomic


def plot_learning_curve(curve: list[list[float]], path: Path, title: str) -> Path:
    """Write a PNG of deterministic evaluation return against environment steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    steps = [s for s, _ in curve]
    returns = [r for _, r in curve]
    ax.plot(steps, returns, marker="o", markersize=3)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())
    return path
