r"""A learned twin in simulator-state coordinates, for the horizon residual without a simulator.

The horizon residual (:mod:`dimctrl.controllers.horizon`) plans in the simulator state
:math:`x = [q, \dot q]`: it rolls the nominal closed loop forward as its reference, predicts
the real robot's closed loop, and linearises it. With the simulator at hand the twin is the
simulator; :class:`StateTwin` is a network that stands in for it on a robot whose simulator
is not available at run time,

.. math::

    x_{k+1} = x_k + \sigma_\Delta \odot g\big((x_k - \mu_x) / \sigma_x,\ (a_k - \mu_a) / \sigma_a\big) + \mu_\Delta,

an MLP :math:`g` on standardised inputs predicting the standardised state change.

It is fitted to the simulator (which is there during pretraining) on the pretrained policy's
own closed loop with action noise of several sizes per episode (the states a perturbed robot
under the residual visits lie around that loop), and optionally also to the simulator's
Jacobians :math:`\partial x_{k+1} / \partial (x_k, a_k)` (Sobolev training, ``jacobian_weight``):
a horizon prediction is only as good as its sensitivities, and the residual plans with them.
:func:`rollout_error` measures what the horizon needs: the distance of the twin's closed
loop from the simulator's after 5, 10 and 20 steps, in typical one-step changes.

The deep incremental model of a DIM-SAC artifact predicts observations from
``(s, a_{t-1}, a_t)``; its 10-step closed-loop rollout on InvertedDoublePendulum is 0.2
typical steps off the simulator's (2.4 at 20 steps), measured to be too far for a horizon
prediction of an unstable robot. This twin is trained for that use.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dimctrl.config import check_types
from dimctrl.networks import mlp
from dimctrl.robot.description import CONSTANT_SCALE
from dimctrl.rollout import transitions, with_noise


@dataclass(frozen=True)
class StateTwinConfig:
    """How a :class:`StateTwin` is built and fitted."""

    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths (SiLU: smooth, so its Jacobians are too)."""
    steps: int = 60_000
    """Simulator transitions collected."""
    noise: tuple[float, ...] = (0.0, 0.1, 0.3, 0.6)
    """Gaussian action noise of the collecting episodes (one drawn per episode), as a share of
    the half range."""
    epochs: int = 40
    batch_size: int = 256
    lr: float = 1e-3
    jacobian_weight: float = 0.0
    """Weight of the Jacobian error (Sobolev training) beside the one-step error; both in
    standardised coordinates."""
    holdout: float = 0.1
    """Share of the transitions held out for the reported errors."""

    def __post_init__(self) -> None:
        check_types(self)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError("config field 'hidden' must list positive widths")
        if self.steps < 100 or self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("config fields need steps >= 100, epochs >= 1, batch_size >= 1, lr > 0")
        if self.jacobian_weight < 0 or not 0 < self.holdout < 1 or min(self.noise, default=0.0) < 0:
            raise ValueError("config fields need jacobian_weight >= 0, holdout in (0, 1), noise >= 0")


class StateTwin(nn.Module):
    """``x' = x + learned change``, in simulator-state coordinates.

    Parameters
    ----------
    env_id : str
        The task (its observation layout maps observations to states).
    obs_dim, state_dim, action_dim, nq : int
        Sizes of the observation, of ``x``, ``a`` and of ``q`` within ``x``.
    hidden : tuple of int
        Hidden widths.
    """

    x_mean: Tensor
    x_std: Tensor
    a_mean: Tensor
    a_std: Tensor
    d_mean: Tensor
    d_std: Tensor

    def __init__(
        self, env_id: str, obs_dim: int, state_dim: int, action_dim: int, nq: int, hidden: tuple[int, ...]
    ) -> None:
        super().__init__()
        self.env_id, self.obs_dim, self.state_dim, self.action_dim, self.nq = env_id, obs_dim, state_dim, action_dim, nq
        self.hidden = tuple(hidden)
        self.net = mlp(state_dim + action_dim, state_dim, self.hidden, nn.SiLU)
        for name, size in (("x", state_dim), ("a", action_dim), ("d", state_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    def spec(self) -> dict[str, Any]:
        """What it takes to rebuild it (for the artifact's metadata)."""
        return {"class": "StateTwin", "env_id": self.env_id, "obs_dim": self.obs_dim, "state_dim": self.state_dim,
                "action_dim": self.action_dim, "nq": self.nq, "hidden": list(self.hidden)}  # fmt: skip

    def set_normalizer(self, x: np.ndarray, a: np.ndarray, x_next: np.ndarray) -> None:
        """Standardise with the statistics of training transitions. A coordinate whose change
        does not vary (Reacher's target) gets a change scale of 0: the twin predicts its mean
        change, exactly, and the network's output for it is ignored."""
        d = x_next - x
        for name, values in (("x", x), ("a", a), ("d", d)):
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(values.mean(0)))
            getattr(self, f"{name}_std").copy_(torch.as_tensor(np.maximum(values.std(0), 1e-8)))
        spread = d.std(0)
        self.d_std.copy_(torch.as_tensor(np.where(spread <= CONSTANT_SCALE * spread.max(), 0.0, spread)))
        # An input that never varies in the data (Hopper's x position, which the observation
        # lacks) is not an input: an infinite scale standardises it to 0 whatever it becomes
        # in a rollout, where a tiny one made a few centimetres of progress a huge input.
        spread = x.std(0)
        unused = spread <= CONSTANT_SCALE * max(float(spread.max()), 1e-12)
        self.x_std.copy_(torch.as_tensor(np.where(unused, np.inf, np.maximum(spread, 1e-8))))

    @property
    def moving(self) -> np.ndarray:
        """Which state coordinates change (the others are predicted constant)."""
        return np.asarray(self.d_std.numpy() > 0)

    def standardise(self, x: Tensor, a: Tensor) -> Tensor:
        return torch.cat([(x - self.x_mean) / self.x_std, (a - self.a_mean) / self.a_std], -1)

    def forward(self, x: Tensor, a: Tensor) -> Tensor:
        """Next states ``(B, nx)`` of states ``(B, nx)`` under actions ``(B, m)``."""
        return x + self.net(self.standardise(x, a)) * self.d_std + self.d_mean


def collect_transitions(
    env_id: str, policy: Callable[[np.ndarray], np.ndarray], steps: int, noise: tuple[float, ...], seed: int,
    jacobians: bool = False, fd_step: float = 1e-5,
) -> dict[str, np.ndarray]:  # fmt: skip
    """The simulator's transitions along the policy's noisy closed loop.

    Returns ``x``, ``a``, ``x_next`` (the nominal simulator's step of each state, as
    :class:`~dimctrl.robot.simulator.BatchSimulator` computes it) and, with
    ``jacobians``, ``jacobian`` ``(N, nx, nx + m)``: central differences of the step in the
    state and the action.
    """
    from dimctrl.robot.simulator import BatchSimulator

    sim = BatchSimulator(env_id)
    env = sim.robot.nominal_env()
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(float), env.action_space.high.astype(float)
    actor = with_noise(policy, low, high, rng, shares=noise, dtype=float)
    steps_taken = list(itertools.islice(transitions(env, actor, seed, rng, measure=sim.robot.measure), steps))
    env.close()
    X = np.array([step.state for step in steps_taken])
    A = np.array([step.action for step in steps_taken])
    nx, m = sim.state_dim, sim.action_dim
    out = {"x": X, "a": A, "x_next": sim.step(X, A)}
    if jacobians:
        J = np.empty((steps, nx, nx + m))
        eye_x, eye_a = fd_step * np.eye(nx), fd_step * np.eye(m)
        for k in range(steps):
            x, a = X[k][None], A[k][None]
            states = np.concatenate([x + eye_x, x - eye_x, np.repeat(x, 2 * m, 0)])
            actions = np.concatenate([np.repeat(a, 2 * nx, 0), a + eye_a, a - eye_a])
            nxt = sim.step(states, actions)
            J[k, :, :nx] = ((nxt[:nx] - nxt[nx : 2 * nx]) / (2 * fd_step)).T
            J[k, :, nx:] = ((nxt[2 * nx : 2 * nx + m] - nxt[2 * nx + m :]) / (2 * fd_step)).T
        out["jacobian"] = J
    return out


def fit_state_twin(
    env_id: str, policy: Callable[[np.ndarray], np.ndarray], config: StateTwinConfig, seed: int,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[StateTwin, dict[str, Any]]:  # fmt: skip
    """Collect the simulator's transitions and fit a :class:`StateTwin` to them.

    Returns the twin (evaluation mode) and a report: held-out one-step and Jacobian errors
    (mean squared, standardised), the closed-loop rollout error (:func:`rollout_error`), the
    seconds spent. ``progress(epoch, loss)`` is called after each epoch.
    """
    from torch.func import jacrev, vmap

    from dimctrl.robot.simulator import BatchSimulator

    start = time.perf_counter()
    torch.manual_seed(seed)
    cfg = config
    data = collect_transitions(env_id, policy, cfg.steps, cfg.noise, seed, jacobians=True)
    collected = time.perf_counter() - start
    sim = BatchSimulator(env_id)
    nx, m = sim.state_dim, sim.action_dim
    twin = StateTwin(env_id, sim.obs_dim, nx, m, sim.nq, cfg.hidden)
    rng = np.random.default_rng(seed)
    order = rng.permutation(cfg.steps)
    n_hold = max(1, int(cfg.holdout * cfg.steps))
    hold, train = order[:n_hold], order[n_hold:]
    twin.set_normalizer(data["x"][train], data["a"][train], data["x_next"][train])
    # Targets in standardised coordinates: the change, and its Jacobian in the inputs.
    f32 = torch.float32
    inputs = twin.standardise(torch.as_tensor(data["x"], dtype=f32), torch.as_tensor(data["a"], dtype=f32)).detach()
    moving = twin.moving  # the loss counts only the coordinates that change
    d_std = np.where(moving, twin.d_std.numpy(), 1.0)
    change = np.where(moving, (data["x_next"] - data["x"] - twin.d_mean.numpy()) / d_std, 0.0)
    target = torch.as_tensor(change, dtype=f32)
    in_std = np.concatenate([twin.x_std.numpy(), twin.a_std.numpy()])
    in_std = np.where(np.isfinite(in_std), in_std, 0.0)  # unused inputs: no sensitivity to learn
    identity = np.concatenate([np.eye(nx), np.zeros((nx, m))], 1)
    jac_n = (data["jacobian"] - identity[None]) * in_std[None, None] / d_std[None, :, None]
    jac = torch.as_tensor(np.where(moving[None, :, None], jac_n, 0.0), dtype=f32)
    mask = torch.as_tensor(moving, dtype=f32)
    net = twin.net

    def masked(z: Tensor) -> Tensor:
        return net(z) * mask

    net_jacobian = vmap(jacrev(masked))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs)
    gen = torch.Generator().manual_seed(seed)
    train_t = torch.as_tensor(train)
    loss_value = float("nan")
    for epoch in range(cfg.epochs):
        perm = train_t[torch.randperm(len(train_t), generator=gen)]
        total, batches = 0.0, 0
        for b in range(0, len(perm), cfg.batch_size):
            rows = perm[b : b + cfg.batch_size]
            loss = ((masked(inputs[rows]) - target[rows]) ** 2).mean()
            if cfg.jacobian_weight > 0:
                loss = loss + cfg.jacobian_weight * ((net_jacobian(inputs[rows]) - jac[rows]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, batches = total + float(loss.detach()), batches + 1
        schedule.step()
        loss_value = total / max(batches, 1)
        if progress is not None:
            progress(epoch + 1, loss_value)
    twin.eval()
    hold_t = torch.as_tensor(hold)
    with torch.no_grad():
        one_step = float(((masked(inputs[hold_t]) - target[hold_t]) ** 2).mean())
    jacobian_error = float(((net_jacobian(inputs[hold_t]) - jac[hold_t]) ** 2).mean().detach())
    starts = data["x"][hold[: min(300, len(hold))]]
    report = {
        "transitions": cfg.steps,
        "final_loss": loss_value,
        "holdout_one_step_mse": one_step,
        "holdout_jacobian_mse": jacobian_error,
        "rollout_error": rollout_error(twin, policy, starts),
        "collect_s": collected,
        "seconds": time.perf_counter() - start,
    }
    return twin, report


def rollout_error(
    twin: StateTwin, policy: Callable[[np.ndarray], np.ndarray], starts: np.ndarray,
    steps: tuple[int, ...] = (5, 10, 20),
) -> dict[str, dict[str, float | None]]:  # fmt: skip
    """How far the twin's closed loop (the policy in the loop) drifts from the simulator's.

    From each start state both are rolled forward with the policy acting on each one's own
    state; the RMS over the coordinates that change of their difference, in the simulator's
    typical one-step change per coordinate (its std over the starts' first steps), is reported
    after each of ``steps``: the median over the starts, the mean over those whose rollout
    stayed finite, and the share that diverged. Non-finite values (a median over mostly
    diverged starts) are reported as None.
    """
    from dimctrl.robot.learned_simulator import LearnedSimulator
    from dimctrl.robot.simulator import BatchSimulator

    sim, learned = BatchSimulator(twin.env_id), LearnedSimulator(twin)
    xs, xl = starts.copy(), starts.copy()
    typical = np.std(sim.step(xs, policy(sim.obs_of(xs))) - xs, 0)
    moving = typical > CONSTANT_SCALE * typical.max()
    out: dict[str, dict[str, float]] = {}
    for k in range(1, max(steps) + 1):
        xs = sim.step(xs, policy(sim.obs_of(xs)))
        with np.errstate(all="ignore"):  # a diverging rollout overflows
            xl = learned.step(xl, policy(learned.obs_of(xl)))
        xl = np.where(np.isfinite(xl), xl, np.nan)
        if k in steps:
            with np.errstate(over="ignore", invalid="ignore"):
                err = np.sqrt(np.mean(((xs - xl)[:, moving] / typical[moving]) ** 2, 1))
            finite = np.isfinite(err)
            out[str(k)] = {
                "median": float(np.median(np.where(finite, err, np.inf))),  # a diverged start counts as far off
                "mean": float(np.mean(err[finite])) if finite.any() else float("inf"),
                "diverged": float(1.0 - finite.mean()),
            }
    return {k: {n: (v if np.isfinite(v) else None) for n, v in row.items()} for k, row in out.items()}
