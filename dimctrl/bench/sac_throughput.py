"""Benchmark: gradient updates per second of dimctrl's SAC against Stable-Baselines3's and
Stable-Baselines-Jax's (SBX, XLA-compiled updates; optional).

All agents get the same sizes (Hopper-v5 shapes: 11-d observations, 3-d actions; two
hidden layers of 256; batch 256; twin critics; automatic entropy tuning), a replay buffer
filled with the same random transitions, and the machine's threads. Timing rounds
alternate between them in one process, so machine noise hits all alike; the report gives
medians over rounds and the ratios of the medians (``ratio_vs_sb3``, ``ratio_vs_sbx``: the
peer's time per update over ours, above 1 when ours is faster). SBX compiles its loop of
``updates_per_round`` updates once, in the untimed warm-up.

Two rows put ours in context on the machine at hand, timed in the same rounds:

* ``dimctrl-autograd``: the same agent differentiated by autograd (``hand_backward=False``),
  what the hand-written backward pass (:mod:`dimctrl.agents.sac_backward`) saves;
* ``matmul-floor``: only the matrix products of one of our updates, replayed on the
  same tensors, with nothing between them: what no implementation with the same products
  and the same matrix kernels can beat. Where a peer is near it, the machine's matrix
  throughput, not the implementation, decides the ratio.

    dimctrl bench sac-throughput --json sac_throughput.json
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from dimctrl.agents.sac import SAC
from dimctrl.batch import Batch
from dimctrl.config import SACConfig, check_types
from dimctrl.fastmath import fast_fp32_matmul
from dimctrl.training.buffer import ReplayBuffer
from dimctrl.version import __version__

OBS_DIM, ACTION_DIM = 11, 3  # Hopper-v5


@dataclass(frozen=True)
class ThroughputConfig:
    """Settings of the SAC throughput benchmark."""

    rounds: int = 15
    """Timing rounds per implementation (alternating)."""
    updates_per_round: int = 40
    """Gradient updates timed in each round."""
    warmup: int = 50
    """Untimed updates before the first round."""
    batch_size: int = 256
    """Transitions per update."""
    buffer_fill: int = 10_000
    """Random transitions put into each replay buffer."""
    include_sb3: bool = True
    """Time Stable-Baselines3's SAC too (needs the `bench` extra)."""
    include_sbx: bool = False
    """Time SBX's SAC too (needs the `sbx` extra: sbx-rl and JAX)."""
    batched_seeds: tuple[int, ...] = ()
    """Also time E seeds trained in one process as one batched agent (``SAC(seeds=E)``), for
    each E here; reported per seed (``dimctrl-xE``: a batched update is E seeds' updates)."""
    seed: int = 0
    """Seed of the random transitions and both agents."""

    def __post_init__(self) -> None:
        check_types(self)


def _random_transitions(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "next_obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(n, ACTION_DIM)).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "terminated": (rng.uniform(size=n) < 0.01),
    }


def _ours(
    cfg: ThroughputConfig, data: dict[str, np.ndarray], seeds: int = 1, hand_backward: bool = True
) -> Callable[[int], None]:
    return _agent_and_runner(cfg, data, seeds, hand_backward)[1]


def _agent_and_runner(
    cfg: ThroughputConfig, data: dict[str, np.ndarray], seeds: int, hand_backward: bool
) -> tuple[SAC, Callable[[int], None]]:
    box = (-np.ones(ACTION_DIM), np.ones(ACTION_DIM))
    sac = SACConfig(batch_size=cfg.batch_size, hand_backward=hand_backward)
    agent = SAC(OBS_DIM, *box, sac, cfg.seed, seeds=seeds)
    buffer = ReplayBuffer(OBS_DIM, ACTION_DIM, cfg.buffer_fill)
    zero = np.zeros(ACTION_DIM, dtype=np.float32)
    for i in range(cfg.buffer_fill):
        buffer.add(
            data["obs"][i], data["action"][i], data["reward"][i], data["next_obs"][i], data["terminated"][i], zero
        )
    generator = torch.Generator().manual_seed(cfg.seed)

    def run(n: int) -> None:
        for _ in range(n):
            batch = buffer.sample(seeds * cfg.batch_size, generator)
            if seeds > 1:  # one batch per seed, (E, B, .)
                fields = Batch.__dataclass_fields__
                batch = Batch(*(getattr(batch, f).reshape(seeds, cfg.batch_size, -1).squeeze(-1) for f in fields))
            agent.update(batch)

    return agent, run


_PRODUCTS = {"mm", "bmm", "addmm", "baddbmm", "matmul", "linalg_vecdot"}  # `a @ b` arrives as matmul


class _RecordProducts(TorchFunctionMode):
    """Records every matrix product called inside it, with its arguments."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]] = []

    def __torch_function__(
        self, func: Callable[..., Any], types: Any, args: tuple[Any, ...] = (), kwargs: dict[str, Any] | None = None
    ) -> Any:
        kwargs = kwargs or {}
        if getattr(func, "__name__", None) in _PRODUCTS:
            self.calls.append((func, args, kwargs))
        return func(*args, **kwargs)


def _matmul_floor(cfg: ThroughputConfig, data: dict[str, np.ndarray]) -> Callable[[int], None]:
    agent, run = _agent_and_runner(cfg, data, 1, True)
    run(1)
    recorder = _RecordProducts()
    with recorder:
        run(1)  # one update: its products and the very tensors they multiplied
    calls = recorder.calls
    fast = agent.config.fast_matmul

    def replay(n: int) -> None:
        with fast_fp32_matmul(fast):
            for _ in range(n):
                for func, args, kwargs in calls:
                    func(*args, **kwargs)

    return replay


def _sb3(cfg: ThroughputConfig, data: dict[str, np.ndarray]) -> Callable[[int], None]:
    try:
        import gymnasium as gym
        from stable_baselines3 import SAC as SB3SAC
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise RuntimeError(
            "Stable-Baselines3 is not installed; install the benchmark extra (pip install -e '.[bench]') "
            "or pass --no-sb3"
        ) from exc

    env = gym.make("Hopper-v5")
    model = SB3SAC("MlpPolicy", env, batch_size=cfg.batch_size, learning_starts=0, device="cpu", seed=cfg.seed)
    _fill_sb3_buffer(model, data, cfg.buffer_fill)
    model._setup_learn(total_timesteps=1)

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=cfg.batch_size)

    return run


def _fill_sb3_buffer(model: Any, data: dict[str, np.ndarray], n: int) -> None:
    for i in range(n):
        model.replay_buffer.add(
            data["obs"][i][None],
            data["next_obs"][i][None],
            data["action"][i][None],
            data["reward"][i : i + 1],
            data["terminated"][i : i + 1],
            [{}],
        )


def _sbx(cfg: ThroughputConfig, data: dict[str, np.ndarray]) -> Callable[[int], None]:
    try:
        import gymnasium as gym
        from sbx import SAC as SBXSAC
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        hint = "install the sbx extra (pip install -e '.[sbx]') or drop --sbx"
        raise RuntimeError(f"SBX is not installed; {hint}") from exc

    env = gym.make("Hopper-v5")
    model = SBXSAC("MlpPolicy", env, batch_size=cfg.batch_size, learning_starts=0, seed=cfg.seed)
    _fill_sb3_buffer(model, data, cfg.buffer_fill)
    model._setup_learn(total_timesteps=1)

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=cfg.batch_size)
        # JAX dispatches asynchronously: wait for the last update before the clock stops.
        import jax

        jax.block_until_ready(model.policy.qf_state.params)

    return run


_VECTOR_FLAGS = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"))


def cpu_model() -> str:
    """The CPU's model name and its widest vector extension, from ``/proc/cpuinfo`` where there is one.

    The matrix products decide much of a SAC update's time, and they run at very different
    speeds on AVX2 and AVX-512 machines, so a throughput figure names the CPU it came from.
    """
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    fields = dict(line.split(":", 1) for line in text.splitlines()[:40] if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("flags", "").split())
    vector = next((name for flag, name in _VECTOR_FLAGS if flag in flags), "no AVX")
    family = f"family {fields.get('cpu family', '?')} model {fields.get('model', '?')}"
    return f"{fields.get('model name', platform.machine())} ({family}, {vector})"


def run_benchmark(cfg: ThroughputConfig, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Time both implementations in alternating rounds and return the summary dict."""
    data = _random_transitions(cfg.buffer_fill, cfg.seed)
    runners: dict[str, Callable[[int], None]] = {
        "dimctrl": _ours(cfg, data),
        "dimctrl-autograd": _ours(cfg, data, hand_backward=False),
        "matmul-floor": _matmul_floor(cfg, data),
    }
    seeds_of = {"dimctrl": 1}
    for e in cfg.batched_seeds:
        if e > 1:
            runners[f"dimctrl-x{e}"], seeds_of[f"dimctrl-x{e}"] = _ours(cfg, data, seeds=e), e
    if cfg.include_sb3:
        runners["sb3"] = _sb3(cfg, data)
    if cfg.include_sbx:
        runners["sbx"] = _sbx(cfg, data)
    for name, run in runners.items():
        if name == "sbx":  # compiles a loop of exactly updates_per_round updates, so warm up with that
            for _ in range(max(1, cfg.warmup // cfg.updates_per_round)):
                run(cfg.updates_per_round)
        else:
            run(cfg.warmup)
    times: dict[str, list[float]] = {name: [] for name in runners}
    for r in range(cfg.rounds):
        order = list(runners)[r % len(runners) :] + list(runners)[: r % len(runners)]  # rotate who goes first
        for name in order:
            start = time.perf_counter()
            runners[name](cfg.updates_per_round)
            times[name].append((time.perf_counter() - start) / cfg.updates_per_round)
        if progress:
            progress(f"round {r + 1}/{cfg.rounds}")
    result: dict[str, Any] = {
        "benchmark": "sac-throughput",
        "shapes": {"obs_dim": OBS_DIM, "action_dim": ACTION_DIM, "hidden": [256, 256], "batch_size": cfg.batch_size},
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "cpu": cpu_model(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "dimctrl": __version__,
        },
    }
    for name, ts in times.items():
        med, seeds = statistics.median(ts), seeds_of.get(name, 1)
        result[name] = {
            "ms_per_update_median": med * 1e3,
            "ms_per_update_min": min(ts) * 1e3,
            "updates_per_s": 1.0 / med,
            "rounds_ms": [t * 1e3 for t in ts],
        }
        if name != "dimctrl" and name in seeds_of:
            per_seed = {"seeds": seeds, "updates_per_s_per_seed": seeds / med, "ms_per_seed_update": med * 1e3 / seeds}
            result[name] |= per_seed
            if "sb3" in times:
                result[name]["ratio_vs_sb3_per_seed"] = statistics.median(times["sb3"]) / (med / seeds)
    for peer in ("sb3", "sbx"):
        if peer in times:
            ours = result["dimctrl"]["ms_per_update_median"]
            result[f"ratio_vs_{peer}"] = result[peer]["ms_per_update_median"] / ours
            paired = [s / o for s, o in zip(times[peer], times["dimctrl"], strict=True)]
            result[f"ratio_vs_{peer}_paired_median"] = statistics.median(paired)
    floor = result["matmul-floor"]["ms_per_update_median"]
    result["times_the_floor"] = {name: result[name]["ms_per_update_median"] / floor for name in times}
    return result
