"""Any policy as the batched NumPy function the controllers call.

The controllers roll the policy in closed loop through the simulator and differentiate it by
finite differences, so they call it on batches of observations ``(B, n) -> (B, m)``.
:func:`as_policy` takes what a user has:

* a dimctrl :class:`~dimctrl.artifacts.Policy` (or a shipped policy's name): its NumPy copy,
  :class:`~dimctrl.frozen.FrozenPolicy`;
* a Stable-Baselines3 model: its deterministic ``predict``; a SAC model's actor is copied to
  NumPy (the same actions, no torch call in the loop);
* any callable from one observation to one action (or from a batch to a batch);
* an object that already speaks the controllers' protocol (``obs_dim``, ``action_dim``,
  ``incremental``, ``rest``, called on batches ``policy(obs)`` or, incremental,
  ``policy(obs, prev)``), as it is.

Every action is clipped into the robot's actuator range.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dimctrl.errors import ControllerError


class BatchPolicy:
    """A policy called on batches: ``policy(obs (B, n)) -> (B, m)`` within ``[low, high]``.

    Parameters
    ----------
    act : callable
        ``(B, n) -> (B, m)``.
    obs_dim, action_dim : int
        Sizes.
    low, high : ndarray
        The actuator range the actions are clipped into.
    name : str
        What the policy is, for messages.
    """

    incremental = False

    def __init__(
        self, act: Callable[[np.ndarray], np.ndarray], obs_dim: int, action_dim: int, low: np.ndarray,
        high: np.ndarray, name: str,
    ) -> None:  # fmt: skip
        self._act, self.obs_dim, self.action_dim, self.name = act, int(obs_dim), int(action_dim), name
        self._low, self._high = np.asarray(low, float), np.asarray(high, float)

    @property
    def rest(self) -> np.ndarray:
        """The range's centre (what a controller falls back to)."""
        return 0.5 * (self._low + self._high)

    def __call__(self, obs: np.ndarray, prev: np.ndarray | None = None) -> np.ndarray:
        obs = np.asarray(obs, float)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        out = np.asarray(self._act(batch), float).reshape(batch.shape[0], self.action_dim)
        out = np.minimum(np.maximum(out, self._low), self._high)
        return out[0] if single else out

    act = __call__


def _sb3_sac_actor(model: Any) -> Callable[[np.ndarray], np.ndarray] | None:
    """A Stable-Baselines3 SAC (or TD3) model's deterministic action in NumPy, where its actor
    is a plain MLP on the flat observation (no normalisation, no state-dependent noise); else None."""
    try:
        import torch.nn as nn
        from stable_baselines3.common.preprocessing import is_image_space
        from stable_baselines3.common.torch_layers import FlattenExtractor
    except ImportError:  # pragma: no cover - SB3 is what made the model
        return None
    from dimctrl.frozen import FrozenMLP

    actor = getattr(model.policy, "actor", None)
    if actor is None or (getattr(model.policy, "normalize_images", False) and is_image_space(model.observation_space)):
        return None
    if not isinstance(getattr(actor, "features_extractor", None), FlattenExtractor):
        return None
    space = model.action_space
    low, high = np.asarray(space.low, float), np.asarray(space.high, float)
    half, mid = 0.5 * (high - low), 0.5 * (high + low)
    if hasattr(actor, "latent_pi") and hasattr(actor, "mu") and not getattr(actor, "use_sde", False):  # SAC
        net = FrozenMLP(nn.Sequential(*actor.latent_pi, actor.mu), np.float64)
    elif isinstance(getattr(actor, "mu", None), nn.Sequential):  # TD3: mu ends in tanh
        layers = list(actor.mu)
        if not isinstance(layers[-1], nn.Tanh):
            return None
        net = FrozenMLP(nn.Sequential(*layers[:-1]), np.float64)
    else:
        return None
    return lambda obs: mid + half * np.tanh(net(obs))


def is_sb3_model(policy: Any) -> bool:
    """Whether ``policy`` looks like a Stable-Baselines3 model (``predict`` and a ``policy``)."""
    return callable(getattr(policy, "predict", None)) and hasattr(policy, "policy") and hasattr(policy, "action_space")


def _vectorised(fn: Callable[[np.ndarray], Any], obs_dim: int, action_dim: int, name: str) -> Callable[..., Any]:
    """``fn`` on batches: itself where it maps a batch row by row as it maps one observation
    (checked once on three probe observations), else a loop over the rows."""
    probes = np.random.default_rng(0).normal(0.0, 0.1, (3, obs_dim))
    try:
        one = [np.asarray(fn(p), float).ravel() for p in probes]
    except Exception as exc:
        raise ControllerError(f"{name}: the policy failed on an observation of length {obs_dim}: {exc}") from exc
    if any(a.shape != (action_dim,) for a in one):
        raise ControllerError(
            f"{name}: the policy returned {one[0].shape} actions; the robot has {action_dim} actuators"
        )
    try:
        batch = np.asarray(fn(probes), float)
        if batch.shape == (3, action_dim) and np.allclose(batch, np.stack(one), rtol=1e-9, atol=1e-12):
            return fn
    except Exception:
        pass
    return lambda obs: np.stack([np.asarray(fn(o), float).ravel() for o in obs])


def as_policy(policy: Any, robot: Any) -> Any:
    """What the controllers call for ``policy`` on ``robot``.

    Parameters
    ----------
    policy : Policy, FrozenPolicy, Stable-Baselines3 model, callable or str
        A dimctrl policy (or the name of a shipped one / an artifact folder), a
        Stable-Baselines3 model (its deterministic action), or a function from an observation
        ``(n,)`` to an action ``(m,)``.
    robot : Robot
        The robot it acts on (its sizes and actuator range).

    Raises
    ------
    ControllerError
        Where the policy's sizes are not the robot's, or it fails on an observation.
    """
    from dimctrl.artifacts import Policy, load_policy
    from dimctrl.frozen import FrozenPolicy

    n, m = robot.obs_dim, robot.action_dim
    if isinstance(policy, str):
        policy = load_policy(policy)
    if isinstance(policy, Policy):
        policy = FrozenPolicy(policy)
    if isinstance(policy, FrozenPolicy):
        if (policy.obs_dim, policy.action_dim) != (n, m):
            raise ControllerError(
                f"the policy's sizes {(policy.obs_dim, policy.action_dim)} are not {robot.name}'s {(n, m)}"
            )
        return policy
    if all(hasattr(policy, k) for k in ("incremental", "obs_dim", "action_dim", "rest")):
        # already the controllers' protocol: called on batches (and an incremental one with the previous actions)
        if (policy.obs_dim, policy.action_dim) != (n, m):
            raise ControllerError(
                f"the policy's sizes {(policy.obs_dim, policy.action_dim)} are not {robot.name}'s {(n, m)}"
            )
        return policy
    if is_sb3_model(policy):
        shape = getattr(policy.observation_space, "shape", None)
        if shape is None or int(np.prod(shape)) != n or int(np.prod(policy.action_space.shape)) != m:
            raise ControllerError(
                f"the Stable-Baselines3 model acts on {shape} observations and {policy.action_space.shape} actions; "
                f"{robot.name} has ({n},) and ({m},)"
            )
        fast = _sb3_sac_actor(policy)
        act = fast if fast is not None else (lambda obs: policy.predict(obs, deterministic=True)[0])
        return BatchPolicy(act, n, m, robot.low, robot.high, f"Stable-Baselines3 {type(policy).__name__}")
    if callable(policy):
        name = getattr(policy, "__name__", type(policy).__name__)
        return BatchPolicy(_vectorised(policy, n, m, name), n, m, robot.low, robot.high, name)
    raise ControllerError(
        "a policy is a callable obs -> action, a dimctrl Policy or a Stable-Baselines3 model; "
        f"got {type(policy).__name__}"
    )


_SB3_ALGORITHMS = ("SAC", "TD3", "DDPG", "PPO", "A2C")


def load_sb3(path: str | os.PathLike[str]) -> Any:
    """A Stable-Baselines3 model from its ``.zip`` (``model.save``), or a shipped one by name
    (``"sb3-sac-HalfCheetah-v5"``); the algorithm is read from the file. Loaded on the CPU.

    Raises
    ------
    ArtifactError
        For a file that is missing, not a Stable-Baselines3 save, or of an algorithm not
        among SAC, TD3, DDPG, PPO, A2C.
    """
    from dimctrl.errors import ArtifactError
    from dimctrl.resources import shipped_policies_dir

    file = Path(path)
    if not file.exists():
        shipped = shipped_policies_dir()
        name = file.name if file.name.endswith(".zip") else f"{file.name}.zip"
        if shipped is not None and str(path) == file.name and (shipped / name).is_file():
            file = shipped / name
        else:
            raise ArtifactError(f"{path}: no such Stable-Baselines3 file (nor a shipped one of that name)")
    try:
        with zipfile.ZipFile(file) as archive:
            module = str(json.loads(archive.read("data"))["policy_class"].get("__module__", ""))
    except (zipfile.BadZipFile, KeyError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"{file}: not a Stable-Baselines3 save ({type(exc).__name__}: {exc})") from exc
    algorithm = module.split(".")[1].upper() if module.startswith("stable_baselines3.") else ""
    if algorithm not in _SB3_ALGORITHMS:
        raise ArtifactError(f"{file}: a policy of {module or 'an unknown module'}; dimctrl loads {_SB3_ALGORITHMS}")
    import stable_baselines3

    return getattr(stable_baselines3, algorithm).load(file, device="cpu")


def load_any(spec: str, env_id: str | None = None) -> tuple[Any, str]:
    """A policy from what a user names on the command line, and its environment id.

    Parameters
    ----------
    spec : str
        A dimctrl policy artifact (a folder, a run folder or a shipped policy's name), a
        Stable-Baselines3 ``.zip`` (a path or a shipped one's name, ``sb3-sac-HalfCheetah-v5``)
        or ``module:function`` (the user's own ``obs -> action`` function, or an object
        :func:`as_policy` takes, importable from the working directory).
    env_id : str, optional
        The robot: required for a policy that does not name its own (Stable-Baselines3, a
        function); for a dimctrl artifact, checked against the one it was trained on.

    Raises
    ------
    DimctrlError
        Where the policy cannot be loaded, or its robot is not known or not ``env_id``.
    """
    from dimctrl.artifacts import load_policy
    from dimctrl.errors import ArtifactError, DimctrlError
    from dimctrl.imports import import_object, is_reference
    from dimctrl.resources import shipped_policies_dir

    shipped = shipped_policies_dir()
    if is_reference(spec) and not Path(spec).exists():
        policy: Any = import_object(spec, "the policy")
    elif spec.endswith(".zip") or (shipped is not None and (shipped / f"{spec}.zip").is_file()):
        policy = load_sb3(spec)
    else:
        try:
            policy = load_policy(spec, env_id=env_id)
        except ArtifactError as exc:
            if Path(spec).exists():  # an artifact that is there but wrong: its own message says what
                raise
            sb3 = ", ".join(sorted(f.stem for f in shipped.glob("*.zip"))) if shipped is not None else "none"
            raise DimctrlError(
                f"policy {spec!r}: not a dimctrl artifact, a Stable-Baselines3 .zip or module:function ({exc}; "
                f"shipped Stable-Baselines3 policies: {sb3})"
            ) from exc
        return policy, policy.env_id
    if env_id is None:
        raise DimctrlError(f"policy {spec!r} does not say which robot it drives: give --env")
    return policy, env_id
