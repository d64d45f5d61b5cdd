"""Plot helpers: matplotlib without a display, figures written atomically as PNG."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from dimctrl import atomic


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG atomically and close it."""
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    pyplot().close(fig)
    atomic.write_bytes(path, buf.getvalue())
    return Path(path)


def plot_learning_curve(curve: list[list[float]], path: Path, title: str) -> Path:
    """Deterministic evaluation return against environment steps, for one run."""
    fig, ax = pyplot().subplots(figsize=(6, 3.6), dpi=120)
    ax.plot([s for s, _ in curve], [r for _, r in curve], marker="o", markersize=3)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)
