"""Run logging: CSV files and TensorBoard, with clean continuation after a resume."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from dimctrl import atomic


class CsvLog:
    """An append-only CSV file with a fixed header.

    On resume from step ``k`` the rows after ``k`` (written after the last checkpoint,
    and about to be redone) are dropped first, so no step appears twice.
    """

    def __init__(self, path: Path, columns: list[str], resume_step: int | None = None) -> None:
        self.path, self.columns = path, columns
        if resume_step is not None and path.exists():
            self._truncate_after(resume_step)
        new = not path.exists() or path.stat().st_size == 0
        self._file = path.open("a", newline="", encoding="utf-8")
        self._writer = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore")
        if new:
            self._writer.writeheader()
            self._file.flush()

    def _truncate_after(self, step: int) -> None:
        with self.path.open(newline="", encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f) if r.get("step") and int(float(r["step"])) <= step]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        atomic.write_text(self.path, buf.getvalue())

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class RunLogger:
    """Writes ``train.csv``, ``eval.csv`` and TensorBoard events under a run folder.

    Metric keys are namespaced (``losses/critic``, ``charts/alpha``, ``eval/return``);
    TensorBoard gets them as they are, the CSV files with ``/`` replaced by ``_``.

    Parameters
    ----------
    run_dir : Path
        The run folder.
    train_keys : list of str
        Metric keys the agent reports (fixes the columns of ``train.csv``).
    resume_step : int, optional
        Step of the checkpoint being resumed; later rows and events are dropped.
    tensorboard : bool
        Also write TensorBoard events under ``run_dir/tb``.
    """

    def __init__(
        self, run_dir: Path, train_keys: list[str], resume_step: int | None = None, tensorboard: bool = True
    ) -> None:
        self._train_keys = train_keys
        cols = ["step", "wall_s", "episodes", "episode_return"] + [k.replace("/", "_") for k in train_keys]
        self.train = CsvLog(run_dir / "train.csv", cols, resume_step)
        self.eval = CsvLog(
            run_dir / "eval.csv", ["step", "wall_s", "return_mean", "return_std", "length_mean"], resume_step
        )
        self.tb: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                self.tb = None
            else:
                purge = None if resume_step is None else resume_step + 1
                self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=purge)

    def log_train(
        self, step: int, wall_s: float, episodes: int, episode_return: float | None, metrics: dict[str, float]
    ) -> None:
        row: dict[str, Any] = {"step": step, "wall_s": round(wall_s, 3), "episodes": episodes}
        row["episode_return"] = "" if episode_return is None else episode_return
        row.update({k.replace("/", "_"): v for k, v in metrics.items()})
        self.train.write(row)
        if self.tb is not None:
            for k, v in metrics.items():
                self.tb.add_scalar(k, v, step)
            if episode_return is not None:
                self.tb.add_scalar("charts/episode_return", episode_return, step)

    def log_eval(self, step: int, wall_s: float, stats: dict[str, Any]) -> None:
        self.eval.write(
            {
                "step": step,
                "wall_s": round(wall_s, 3),
                **{k: stats[k] for k in ("return_mean", "return_std", "length_mean")},
            }
        )
        if self.tb is not None:
            self.tb.add_scalar("eval/return", stats["return_mean"], step)
            self.tb.add_scalar("eval/return_std", stats["return_std"], step)

    def close(self) -> None:
        self.train.close()
        self.eval.close()
        if self.tb is not None:
            self.tb.close()
