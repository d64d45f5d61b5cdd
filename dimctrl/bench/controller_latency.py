"""Benchmark: time per ``OneStepController.compute()`` call, LQR and MPC, with cvxpy for comparison.

For each environment the shipped SAC policy is paired with an affine incremental model
(3x200, the DIM-SAC default) fitted briefly on the policy's own noisy data, so the
linearisation, the gains and the OSQP problems are those of a real task. The controller
then runs in closed loop on a perturbed copy of the task (weak actuators: the residual is
active, the identified gain moves) and every ``compute()`` call is timed: the policy
and model evaluation, the identification, the gain update and the solve. The OSQP solve
alone comes from the controller's diagnostics. For MPC, a sample of the very problems the
controller solved is re-solved by the cvxpy formulation
(:class:`~dimctrl.baselines.mpc_reference.ReferenceMPC`, parametrised, compiled once);
``ratio_vs_cvxpy`` is the cvxpy re-solve median over OSQP's median on the same problems.

The horizon residual (``horizon lqr``, ``horizon mpc``,
:class:`~dimctrl.controllers.horizon.ResidualController`) is timed with the shipped DIM-SAC
policy of each task and its defaults, with the split of each call into identification,
rollouts, Jacobians and solve (``split_us``, medians); a task's horizon settings take turns
of ``turn`` calls, so that their rows compare side by side. Tasks without a shipped SAC policy
(InvertedDoublePendulum, Reacher) get the horizon settings only.

    dimctrl bench controller-latency --json latency.json
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dimctrl.artifacts import load_policy
from dimctrl.baselines.mpc import MPCConfig
from dimctrl.baselines.mpc_reference import ReferenceMPC
from dimctrl.baselines.one_step import OneStepConfig, OneStepController
from dimctrl.baselines.twin import ModelTwin
from dimctrl.config import FitConfig, ModelConfig, check_types
from dimctrl.envs import make_env
from dimctrl.frozen import FrozenPolicy
from dimctrl.models.data import collect
from dimctrl.models.fit import fit_model
from dimctrl.models.incremental import IncrementalModel
from dimctrl.resources import shipped_policies
from dimctrl.rollout import run_episode

SCENARIOS = {
    "InvertedPendulum-v5": "ip-weak-actuator",
    "InvertedDoublePendulum-v5": "idp-damped",
    "Hopper-v5": "hopper-weak-actuators",
    "Reacher-v5": "reacher-weak-actuators",
}
HORIZON_SETTINGS = (
    "horizon lqr", "horizon mpc", "horizon lqr learned", "horizon mpc learned", "horizon mpc adapted",
    "horizon mpc value", "horizon mpc held", "horizon mpc one-thread", "horizon mpc each-step",
    "horizon mpc inline", "horizon mpc deferred", "horizon mpc osqp",
)  # fmt: skip
"""The horizon residual's settings; the ``learned`` and ``adapted`` ones (the learned state twin,
identified or with its network adapted) run where the shipped artifact carries one; ``held``
linearises every third step (``h-mpc-held``); ``one-thread`` uses no helper thread
(``h-mpc-one-thread``); ``each-step`` solves a plan at every step (``h-mpc-each-step``; by
default a plan is kept for up to three steps where nothing touches); ``inline`` learns from
each step before its action, ``deferred`` after it on every robot (``h-mpc-inline``,
``h-mpc-deferred``; by default after it on Hopper alone); ``osqp`` solves the constrained
problems by OSQP alone (``h-mpc-osqp``; by default DAQP's active-set method first). Deferred
learning is waited for
between the calls, outside their time, and reported apart (``deferred_us``, and the sum
``call_and_deferred_us`` against ``control_period_us``)."""


@dataclass(frozen=True)
class LatencyConfig:
    """Settings of the controller-latency benchmark."""

    envs: tuple[str, ...] = ("InvertedPendulum-v5", "Hopper-v5")
    steps: int = 2000
    """Timed compute() calls per controller setting."""
    warmup: int = 50
    """Untimed calls first (solver set-up, caches)."""
    cvxpy_samples: int = 100
    """MPC problems re-solved by cvxpy per setting."""
    data_steps: int = 4000
    """Transitions to fit the benchmark's model on."""
    only: str = ""
    """Time only the settings whose name contains this text (empty: all)."""
    seed: int = 0
    turn: int = 100
    """The horizon settings of a task take turns of this many calls (:func:`time_horizons`)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.steps < 1 or self.warmup < 0 or self.cvxpy_samples < 0 or self.data_steps < 1 or self.turn < 1:
            raise ValueError(
                "config fields need steps >= 1, warmup >= 0, cvxpy_samples >= 0, data_steps >= 1 and turn >= 1"
            )
        if not self.envs:
            raise ValueError("config field 'envs' must name at least one environment")


@dataclass(frozen=True)
class Setting:
    name: str
    config: OneStepConfig


def settings() -> list[Setting]:
    """The controller settings timed: gain-update choices, both error models, MPC horizons."""
    base = OneStepConfig()
    out = [
        Setting("lqr (riccati step, default)", replace(base, mode="lqr")),
        Setting("lqr (cached dlqr)", replace(base, mode="lqr", gain_update="cached")),
        Setting("lqr (dlqr every step)", replace(base, mode="lqr", gain_update="exact")),
        Setting("lqr paper error model", replace(base, mode="lqr", error_model="paper")),
        Setting("none (policy + identification)", replace(base, mode="none")),
    ]
    for horizon in (10, 20):
        mpc = MPCConfig(horizon=horizon)
        out.append(Setting(f"mpc H={horizon}", replace(base, mode="mpc", mpc=mpc)))
        paper = replace(base, mode="mpc", error_model="paper", mpc=mpc)
        out.append(Setting(f"mpc H={horizon} paper error model", paper))
    resync = replace(base, mode="mpc", mpc=MPCConfig(horizon=20), resync_every=5)
    out.append(Setting("mpc H=20 resync 5 (Jacobian A, n+m states)", resync))
    return out


def _stats(seconds: list[float]) -> dict[str, float | None]:
    us = np.asarray(seconds) * 1e6
    if len(us) == 0:  # e.g. no solver in mode "none"
        return {"median": None, "p99": None, "mean": None}
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "mean": float(us.mean())}


def benchmark_model(env_id: str, cfg: LatencyConfig) -> tuple[Any, IncrementalModel]:
    """The shipped policy for ``env_id`` and an affine model fitted on its noisy data."""
    torch.manual_seed(cfg.seed)
    policy = load_policy(f"sac-{env_id}", env_id)
    env = make_env(env_id, seed=cfg.seed)
    data = collect(env, cfg.data_steps, policy.act, seed=cfg.seed, action_noise=0.2)
    env.close()
    n, m = data.obs.shape[1], data.action.shape[1]
    model = IncrementalModel(n, m, ModelConfig(form="affine"))
    fit_model(model, data, FitConfig(max_epochs=10, patience=3), seed=cfg.seed)
    return policy, model.eval()


def time_setting(
    env_id: str, policy: Any, model: IncrementalModel, setting: Setting, cfg: LatencyConfig
) -> dict[str, Any]:
    """Closed loop on the perturbed task; per-call times and what the solver did."""
    env = make_env(env_id, scenario=SCENARIOS.get(env_id), seed=cfg.seed)
    spec = policy.action_spec
    ctrl = OneStepController(FrozenPolicy(policy), ModelTwin(model), spec.low, spec.high, setting.config)
    compute, solve, iters, problems = [], [], [], []
    statuses: dict[str, int] = {}
    trace: list[tuple[np.ndarray, bool]] = []  # observations, and whether reset came first
    sample_every = max(1, cfg.steps // max(cfg.cvxpy_samples, 1))
    episodes = 0

    def record(k: int, obs: np.ndarray, elapsed: float, began: bool) -> None:
        nonlocal episodes
        trace.append((obs, began))
        d = ctrl.diagnostics
        assert d is not None
        if k >= cfg.warmup:
            compute.append(elapsed)
            statuses[d.status] = statuses.get(d.status, 0) + 1
            if d.solver != "none":
                solve.append(d.solve_time)
                iters.append(d.iterations)
            mpc = ctrl._mpc
            solved = d.solver == "osqp" and not d.fallback
            if solved and mpc is not None and mpc.last_problem is not None and (k - cfg.warmup) % sample_every == 0:
                problems.append((mpc.last_problem, d.solve_time))
        episodes += int(began)

    _closed_loop(ctrl, env, cfg, record)
    fresh = OneStepController(FrozenPolicy(policy), ModelTwin(model), spec.low, spec.high, setting.config)
    replayed = _replay(fresh, trace, cfg.warmup)
    d = ctrl.diagnostics
    assert d is not None
    row: dict[str, Any] = {
        "env": env_id,
        "setting": setting.name,
        "mode": setting.config.mode,
        "error_model": setting.config.error_model,
        "horizon": setting.config.mpc.horizon if setting.config.mode == "mpc" else None,
        "obs_dim": ctrl.n,
        "action_dim": ctrl.m,
        "calls": len(compute),
        "episodes": episodes,
        "compute_us": _stats(compute),
        "compute_replayed_us": _stats(replayed),
        "statuses": statuses,
        "solve_us": _stats(solve),
        "iterations_median": float(np.median(iters)) if iters else None,
        "gain_recompute_fraction": d.counts["gain_recomputes"] / max(d.counts["steps"], 1),
        "fallbacks": d.counts["fallbacks"],
        "supervisor_trips": d.counts["supervisor_trips"],
        "identified_gain": None if d.gain is None else [float(g) for g in d.gain],
    }
    if problems and ctrl._mpc is not None:
        row.update(_cvxpy(ctrl._mpc, problems))
    return row


_OnCall = Callable[[int, np.ndarray, float, bool], None]


def _closed_loop(ctrl: Any, env: Any, cfg: LatencyConfig, on_call: _OnCall) -> None:
    """Run ``ctrl`` on ``env`` for ``cfg.warmup + cfg.steps`` timed calls, episode after episode
    (seeds ``cfg.seed + n``); ``on_call(k, obs, seconds, began)`` after each call, with its index,
    observation, seconds and whether an episode began with it. Closes ``env``."""
    calls, episode, done = cfg.warmup + cfg.steps, 0, 0
    try:
        while done < calls:
            first = done

            def record(step: int, obs: np.ndarray, action: np.ndarray, seconds: float, first: int = first) -> None:
                on_call(first + step, obs, seconds, step == 0)

            done += run_episode(env, ctrl, cfg.seed + episode, calls - done, record).steps
            episode += 1
    finally:
        env.close()


def _has_part(env_id: str, part: str) -> bool:
    from dimctrl.artifacts import read_metadata

    return part in read_metadata(shipped_policies()[f"dim-sac-{env_id}"])


class _HorizonTimer:
    """One horizon setting (shipped DIM-SAC policy) in closed loop on its own copy of the
    perturbed task, stepped :meth:`advance` calls at a time so that settings can take turns;
    each call timed, its split and what it did recorded; :meth:`result` the row."""

    def __init__(self, env_id: str, name: str, cfg: LatencyConfig) -> None:
        from dimctrl.controllers.horizon import ResidualController
        from dimctrl.settings import get_setting

        words = name.split()  # "horizon mpc learned": the setting h-mpc-learned of dimctrl finetune
        config = get_setting("-".join(["h", *words[1:]])).residual_config()
        self.env_id, self.name, self.words, self.cfg = env_id, name, words, cfg
        self.ctrl = ResidualController.from_artifact(f"dim-sac-{env_id}", env_id=env_id, config=config)
        self.env = make_env(env_id, scenario=SCENARIOS.get(env_id), seed=cfg.seed)
        self.calls, self.episodes = 0, 0
        self._obs: np.ndarray | None = None  # None: an episode starts at the next call
        self.compute: list[float] = []
        self.parts: list[dict[str, float]] = []
        self.planned: list[tuple[float, dict[str, float]]] = []  # the calls that solved a plan
        self.deferred: list[float] = []  # each call's work left for after its action, in seconds (0: none)
        self.fallbacks = self.reused = 0

    @property
    def done(self) -> bool:
        return self.calls >= self.cfg.warmup + self.cfg.steps

    def advance(self, calls: int) -> None:
        """At most ``calls`` more calls (episodes seeded ``cfg.seed + n``, cut where the turn ends
        and taken up again at the next); closes the task once all are made."""
        ctrl = self.ctrl
        for _ in range(calls):
            if self.done:
                break
            began = self._obs is None
            if self._obs is None:
                self._obs, _ = self.env.reset(seed=self.cfg.seed + self.episodes)
                ctrl.reset(self._obs)
                self.episodes += 1
            start = time.perf_counter()
            action = ctrl.compute(self._obs)
            elapsed = time.perf_counter() - start
            self._record(elapsed, began)
            self._obs, _, terminated, truncated, _ = self.env.step(action)
            if terminated or truncated:
                self._obs = None
        if self.done:
            self.env.close()

    def _record(self, elapsed: float, began: bool) -> None:
        d = self.ctrl.diagnostics
        assert d is not None
        # The learning left for after the action, waited for here, outside the call's time: on a
        # robot it runs while the robot moves, within the control period (the sum is reported).
        later = self.ctrl.settle()
        k, self.calls = self.calls, self.calls + 1
        if k < self.cfg.warmup:
            return
        self.compute.append(elapsed)
        self.deferred.append(0.0 if later is None else later * 1e-6)
        self.parts.append(d.timings_us)
        self.fallbacks += int(d.fallback)
        self.reused += int(d.status == "reused")
        if d.status != "reused":
            self.planned.append((elapsed, d.timings_us))

    def result(self) -> dict[str, Any]:
        ctrl, compute, parts, planned = self.ctrl, self.compute, self.parts, self.planned
        split = {key: float(np.median([p[key] for p in parts])) for key in parts[0] if key != "total"}
        return {
            "env": self.env_id,
            "setting": self.name,
            "mode": f"horizon-{self.words[1]}",
            "twin": ctrl.config.twin,
            "horizon": ctrl.config.horizon,
            "obs_dim": ctrl.n,
            "action_dim": ctrl.m,
            "calls": len(compute),
            "episodes": self.episodes,
            "compute_us": _stats(compute),
            "split_us": split,
            "solve_us": {"median": split["solve"], "p99": None, "mean": None},
            "deferred_learning": ctrl.model.deferred,
            "deferred_us": _stats(self.deferred),
            "call_and_deferred_us": _stats([c + d for c, d in zip(compute, self.deferred, strict=True)]),
            "control_period_us": float(ctrl.robot.model.opt.timestep * ctrl.robot.frame_skip) * 1e6,
            "fallbacks": self.fallbacks,
            "plans_kept_share": self.reused / len(compute),
            "planning_compute_us": _stats([t for t, _ in planned]),
            "planning_split_us": {key: float(np.median([p[key] for _, p in planned])) for key in split}
            if planned
            else None,
            "identified_scales": len(ctrl.model.identifier.parameters),
        }


def time_horizons(env_id: str, names: list[str], cfg: LatencyConfig) -> list[dict[str, Any]]:
    """The horizon settings ``names`` on ``env_id``, side by side: they take turns of
    ``cfg.turn`` calls each until every one has made its calls, so that a machine that slows
    or speeds up meanwhile (a shared one drifted 1784-2529 µs on four runs of one setting in a
    row) weighs on every setting alike. One row per setting, in the order of ``names``."""
    timers = [_HorizonTimer(env_id, name, cfg) for name in names]
    while not all(t.done for t in timers):
        for timer in timers:
            timer.advance(cfg.turn)
    return [t.result() for t in timers]


def _replay(ctrl: OneStepController, trace: list[tuple[np.ndarray, bool]], warmup: int) -> list[float]:
    """The same observations fed back to back to a fresh controller (no simulator in between):
    the controller's own cost, without the cache traffic of the simulator step between calls."""
    times = []
    for k, (obs, reset) in enumerate(trace):
        if reset:
            ctrl.reset(obs)
        start = time.perf_counter()
        ctrl.compute(obs)
        if k >= warmup:
            times.append(time.perf_counter() - start)
    return times


def _cvxpy(mpc: Any, problems: list[tuple[tuple[np.ndarray, ...], float]]) -> dict[str, Any]:
    """Re-solve the recorded problems with the cvxpy formulation (OSQP backend, DPP)."""
    ref = ReferenceMPC(mpc)
    eps = mpc.config.eps
    ref.solve(*problems[0][0], solver="OSQP", eps_abs=eps, eps_rel=eps, warm_start=True)  # compile once
    times, osqp_times, failed = [], [], 0
    for inputs, osqp_time in problems:
        start = time.perf_counter()
        try:
            ref.solve(*inputs, solver="OSQP", eps_abs=eps, eps_rel=eps, warm_start=True)
        except RuntimeError:  # cvxpy's OSQP call did not reach optimal where ours did
            failed += 1
            continue
        times.append(time.perf_counter() - start)
        osqp_times.append(osqp_time)
    cvx, ours = _stats(times), _stats(osqp_times)
    if cvx["median"] is None or ours["median"] is None:
        return {"cvxpy_samples": 0, "cvxpy_not_optimal": failed}
    return {
        "cvxpy_resolve_us": cvx,
        "osqp_on_same_problems_us": ours,
        "ratio_vs_cvxpy": cvx["median"] / ours["median"],
        "cvxpy_samples": len(times),
        "cvxpy_not_optimal": failed,
    }


def plan(cfg: LatencyConfig) -> list[tuple[str, list[Setting], list[str]]]:
    """What the benchmark times: per environment the one-step settings (with the shipped SAC
    policy) and the horizon settings (with the shipped DIM-SAC policy and the parts they need).

    Raises
    ------
    DimctrlError
        On an unknown environment, or when nothing at all would be timed (no shipped policy for
        the environments, or no setting whose name contains ``cfg.only``), listing what exists.
    """
    from dimctrl.envs import list_envs
    from dimctrl.errors import DimctrlError, UnknownNameError

    known = list_envs()
    for env_id in cfg.envs:
        if env_id not in known:
            raise UnknownNameError(f"unknown environment {env_id!r}; dimctrl envs lists the known ones")
    shipped = shipped_policies()
    out = []
    for env_id in cfg.envs:
        one_step = [s for s in settings() if cfg.only in s.name] if f"sac-{env_id}" in shipped else []
        horizon = []
        for name in [h for h in HORIZON_SETTINGS if cfg.only in h]:
            part = "state_twin" if "learned" in name or "adapted" in name else "value" if "value" in name else None
            if f"dim-sac-{env_id}" in shipped and (part is None or _has_part(env_id, part)):
                horizon.append(name)
        out.append((env_id, one_step, horizon))
    if not any(one_step or horizon for _, one_step, horizon in out):
        tasks = sorted({name.removeprefix("dim-").removeprefix("sac-") for name in shipped})
        names = [s.name for s in settings()] + list(HORIZON_SETTINGS)
        raise DimctrlError(
            f"nothing to time on {', '.join(cfg.envs)}"
            + (f" with settings containing {cfg.only!r}" if cfg.only else "")
            + f"; the benchmark times the shipped policies of {', '.join(tasks)}, settings: {'; '.join(names)}"
        )
    return out


def run_benchmark(cfg: LatencyConfig, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every setting on every environment; returns the JSON-ready result."""
    say = progress or (lambda _msg: None)
    rows = []
    todo = plan(cfg)
    torch.set_num_threads(1)
    for env_id, one_step, horizon in todo:
        if one_step:
            say(f"{env_id}: fitting the benchmark model")
            policy, model = benchmark_model(env_id, cfg)
            for setting in one_step:
                say(f"{env_id}: {setting.name}")
                rows.append(time_setting(env_id, policy, model, setting, cfg))
        if horizon:
            say(f"{env_id}: {', '.join(horizon)}, side by side")
            rows.extend(time_horizons(env_id, horizon, cfg))
    return {
        "benchmark": "controller-latency",
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "torch_threads": torch.get_num_threads(),
        },
        "config": {
            "steps": cfg.steps,
            "warmup": cfg.warmup,
            "cvxpy_samples": cfg.cvxpy_samples,
            "scenarios": {e: SCENARIOS.get(e) for e in cfg.envs},
        },
        "results": rows,
    }


def plot(result: dict[str, Any], path: Path) -> Path:
    """Horizontal bars of median and p99 compute() time per setting, one panel per environment."""
    from matplotlib.ticker import NullFormatter

    from dimctrl.plotting import pyplot, save_figure

    envs = list(dict.fromkeys(r["env"] for r in result["results"]))
    fig, axes = pyplot().subplots(1, len(envs), figsize=(7.5 * len(envs), 4.8), dpi=120, squeeze=False)
    for ax, env_id in zip(axes[0], envs, strict=True):
        rows = [r for r in result["results"] if r["env"] == env_id]
        y = np.arange(len(rows))
        ax.barh(y + 0.2, [r["compute_us"]["median"] for r in rows], height=0.4, label="median")
        ax.barh(y - 0.2, [r["compute_us"]["p99"] for r in rows], height=0.4, label="p99")
        ax.set_yticks(y, [r["setting"] for r in rows])
        ax.invert_yaxis()
        ax.set_xscale("log")
        top = max(r["compute_us"]["p99"] for r in rows)
        ticks = [t for t in (100, 300, 1000, 3000, 10000, 30000) if t < 2 * top]
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlim(left=50)
        ax.set_xlabel("compute() per call in closed loop, microseconds (log)")
        ax.set_title(f"{env_id} (n={rows[0]['obs_dim']}, m={rows[0]['action_dim']})")
        ax.grid(alpha=0.3, axis="x")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right")
    fig.tight_layout(rect=(0, 0, 0.94, 1))
    return save_figure(fig, path)
