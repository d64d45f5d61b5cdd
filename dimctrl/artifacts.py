"""Saved policies: safetensors weights plus JSON metadata, written atomically.

An artifact is a folder::

    policy/
      metadata.json                     # what it is, for which env, how it was trained
      actor-1a2b3c4d.safetensors        # weights; the name carries a hash of the content

``metadata.json`` lists each weights file with its SHA-256 and carries a SHA-256 of its own
content (``metadata_sha256``, over the canonical JSON of every other key), so an edited
bound or configuration is reported like an edited weight. A new artifact is written whole
into a hidden folder beside its place and renamed into it. An existing one is replaced in
place: weights files first under content-derived names, then the metadata atomically, then
the files the old metadata named and the new one does not are removed (no other file is
touched); a crash at any point leaves either the old or the new artifact intact, never a
mix. Loading checks the format, the version, every hash, and every tensor's shape against
the metadata, and fails with a message that says which of these went wrong.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from dimctrl import atomic
from dimctrl.agents.actor import TanhGaussianActor
from dimctrl.errors import ArtifactError
from dimctrl.observations import ObservationError, check_observation
from dimctrl.resources import resolve_artifact_path, shipped_policies
from dimctrl.version import __version__

log = logging.getLogger(__name__)
FORMAT = "dimctrl-policy"
FORMAT_VERSION = 2
"""2: the metadata carries its own checksum (1 had checksums of the weights only)."""
METADATA = "metadata.json"
_WEIGHTS_FILE = re.compile(r"[A-Za-z0-9_-]+-[0-9a-f]{8}\.safetensors")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _metadata_digest(meta: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of ``meta`` without its own digest."""
    body = {k: v for k, v in meta.items() if k != "metadata_sha256"}
    return _sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8"))


def _write_metadata(directory: Path, meta: Mapping[str, Any]) -> None:
    atomic.write_json(directory / METADATA, {**meta, "metadata_sha256": _metadata_digest(meta)})


def save_artifact(
    directory: str | os.PathLike[str],
    weights: Mapping[str, Mapping[str, torch.Tensor]],
    metadata: Mapping[str, Any],
) -> Path:
    """Write an artifact folder atomically.

    Parameters
    ----------
    directory : path
        The artifact folder (created if missing; an existing artifact is replaced).
    weights : mapping
        ``{part: state_dict}``, e.g. ``{"actor": actor.state_dict()}``; one safetensors
        file per part.
    metadata : mapping
        JSON-serialisable description; ``format``, versions, file list and shapes are
        added here.

    Returns
    -------
    Path
        The artifact folder.
    """
    directory = Path(directory)
    if directory.exists() and not (directory.is_dir() and not any(directory.iterdir())):
        try:
            previous = {f["file"] for f in read_metadata(directory)["files"].values()}
        except ArtifactError:  # no artifact here yet (or not a readable one): nothing of ours to remove
            previous = set()
        _write_artifact(directory, weights, metadata, previous)
        return directory
    # A new artifact: written whole into a hidden sibling folder, then renamed into place, so
    # that a failure leaves nothing half-written behind.
    directory.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".partial", dir=directory.parent))
    try:
        os.chmod(partial, 0o777 & ~atomic.umask())  # the folder as mkdir would make it
        _write_artifact(partial, weights, metadata, set())
        os.rename(partial, directory)  # replaces an empty folder, never a full one
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return directory


def _write_artifact(
    directory: Path, weights: Mapping[str, Mapping[str, torch.Tensor]], metadata: Mapping[str, Any],
    previous: set[str],
) -> None:  # fmt: skip
    """Weights files, then the metadata, then the weights files in ``previous`` (those the old
    metadata named) that the new metadata does not name."""
    files: dict[str, Any] = {}
    for part, state in weights.items():
        tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
        blob = st_save(tensors)
        digest = _sha256(blob)
        name = f"{part}-{digest[:8]}.safetensors"
        if not (directory / name).exists():
            atomic.write_bytes(directory / name, blob)
        files[part] = {
            "file": name,
            "sha256": digest,
            "shapes": {k: list(v.shape) for k, v in tensors.items()},
        }
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "dimctrl_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **metadata,
        "files": files,
    }
    _write_metadata(directory, meta)
    for stale in previous - {f["file"] for f in files.values()}:
        (directory / stale).unlink(missing_ok=True)


def read_metadata(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check an artifact's ``metadata.json`` (format and version only).

    Raises
    ------
    ArtifactError
        If the folder or file is missing, is not JSON, or is not a dimctrl artifact of a
        version this library reads.
    """
    path = Path(directory) / METADATA
    if not Path(directory).is_dir():
        shipped = ", ".join(shipped_policies()) or "(none installed)"
        raise ArtifactError(f"{directory}: no such artifact folder (shipped policies, usable by name: {shipped})")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ArtifactError(f"{directory}: not an artifact (no {METADATA})") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: corrupt metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ArtifactError(f"{path}: not a {FORMAT} artifact (format = {meta.get('format')!r})")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: artifact format version {version!r} is newer than this dimctrl "
            f"({__version__}) reads (<= {FORMAT_VERSION}); upgrade dimctrl"
        )
    if version < FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: artifact format version {version} has no metadata checksum; if you trust this artifact, "
            f"add one with dimctrl.artifacts.upgrade_artifact({str(directory)!r})"
        )
    if meta.get("metadata_sha256") != _metadata_digest(meta):
        raise ArtifactError(f"{path}: metadata checksum mismatch; the file was changed after saving")
    files = meta.get("files")
    if not isinstance(files, dict) or not files:
        raise ArtifactError(f"{path}: metadata lists no weights files")
    for part, entry in files.items():
        name = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(name, str) or not _WEIGHTS_FILE.fullmatch(name):
            raise ArtifactError(
                f"{path}: weights file of {part!r} is {name!r}; expected a file name inside the artifact folder "
                "like 'actor-1a2b3c4d.safetensors'"
            )
    return meta


def upgrade_artifact(directory: str | os.PathLike[str]) -> Path:
    """Add the metadata checksum to a format-1 artifact, after checking its weights.

    Only for artifacts you trust: the checksum records the metadata as it is now.

    Raises
    ------
    ArtifactError
        If it is not a format-1 artifact or a weights file fails its own checksum.
    """
    directory = artifact_dir(directory)
    path = directory / METADATA
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: cannot read metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != 1:
        raise ArtifactError(f"{path}: not a format-1 {FORMAT} artifact; nothing to upgrade")
    meta["format_version"] = FORMAT_VERSION
    for part, entry in meta.get("files", {}).items():
        if not _WEIGHTS_FILE.fullmatch(str(entry.get("file"))):
            raise ArtifactError(f"{path}: weights file of {part!r} is {entry.get('file')!r}, not a file name")
        load_weights(directory, part, meta)
    _write_metadata(directory, meta)
    return directory


def load_weights(directory: str | os.PathLike[str], part: str, meta: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Load one part's tensors, checking its hash and the shapes the metadata records.

    Raises
    ------
    ArtifactError
        If the file is missing, truncated, altered, or holds other tensors than recorded.
    """
    entry = meta["files"].get(part)
    if entry is None:
        raise ArtifactError(f"{directory}: artifact has no '{part}' weights (has: {', '.join(meta['files'])})")
    path = Path(directory) / entry["file"]
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot read weights file ({exc.strerror or exc})") from exc
    if _sha256(blob) != entry["sha256"]:
        raise ArtifactError(
            f"{path}: checksum mismatch ({len(blob)} bytes); the file is truncated or was changed after saving"
        )
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError) as exc:  # pragma: no cover - the hash catches corruption first
        raise ArtifactError(f"{path}: not a valid safetensors file ({exc})") from exc
    shapes = {k: list(v.shape) for k, v in tensors.items()}
    if shapes != entry["shapes"]:
        raise ArtifactError(f"{path}: tensor shapes {shapes} do not match the metadata {entry['shapes']}")
    return tensors


@dataclass(frozen=True)
class BoxSpec:
    """Shape and bounds of an observation or action box, as stored in metadata."""

    shape: tuple[int, ...]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_space(cls, space: Any) -> BoxSpec:
        return cls(tuple(space.shape), np.asarray(space.low, np.float64), np.asarray(space.high, np.float64))

    def to_dict(self) -> dict[str, Any]:
        finite = lambda a: [float(x) if np.isfinite(x) else None for x in a.ravel()]  # noqa: E731
        return {"shape": list(self.shape), "low": finite(self.low), "high": finite(self.high)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoxSpec:
        def arr(values: list[float | None], fill: float) -> np.ndarray:
            return np.array([fill if v is None else v for v in values], dtype=np.float64).reshape(d["shape"])

        return cls(tuple(d["shape"]), arr(d["low"], -np.inf), arr(d["high"], np.inf))


class Policy:
    """A pretrained policy loaded from an artifact: ``act(obs) -> action``.

    The action is deterministic (the mode of the squashed Gaussian), in environment
    units, and always inside the action box. Use :func:`load_policy` to create one. An
    incremental policy (``increment_limit`` not None) also needs the action applied one
    step earlier: ``act(obs, prev_action)``.
    """

    def __init__(
        self,
        actor: TanhGaussianActor,
        obs_spec: BoxSpec,
        action_spec: BoxSpec,
        metadata: dict[str, Any],
        increment_limit: float | None = None,
    ):
        self.actor = actor.eval()
        self.observation_spec = obs_spec
        self.action_spec = action_spec
        self.metadata = metadata
        self.env_id: str = metadata["env_id"]
        self.increment_limit = increment_limit
        self._low = action_spec.low.astype(np.float32)
        self._high = action_spec.high.astype(np.float32)

    @property
    def obs_dim(self) -> int:
        return int(self.observation_spec.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.action_spec.shape[0])

    @torch.inference_mode()
    def act(self, obs: Any, prev_action: Any = None) -> np.ndarray:
        """Deterministic action for one observation ``(obs_dim,)`` or a batch ``(B, obs_dim)``
        (and, for an incremental policy, the previous actions ``(action_dim,)`` / ``(B, action_dim)``)."""
        who = f"policy for {self.env_id}"
        x = check_observation(obs, self.obs_dim, who)
        prev = None
        if self.increment_limit is not None:
            if prev_action is None:
                raise ObservationError(f"{who} is incremental: call act(obs, prev_action) with the last action applied")
            prev = check_observation(prev_action, self.action_dim, f"{who} (previous action)")
            if prev.shape[:-1] != x.shape[:-1]:
                raise ObservationError(f"{who}: {x.shape} observations but {prev.shape} previous actions")
            x = np.concatenate([x, prev], -1)
        squashed = self.actor.deterministic(torch.from_numpy(x)).numpy()
        overflow = np.isnan(squashed)
        if overflow.any():  # the float32 network overflowed on values near the float32 limit
            log.warning("%s: the network's output is not finite for this observation; the action is %s", who,
                        "the range's centre" if prev is None else "the previous one")  # fmt: skip
            squashed = np.where(overflow, 0.0, squashed)
        if prev is not None and self.increment_limit is not None:
            action = prev + self.increment_limit * (self._high - self._low) * squashed
        else:
            action = self._low + (squashed + 1.0) * 0.5 * (self._high - self._low)
        return np.clip(action, self._low, self._high)

    __call__ = act


def save_policy(
    directory: str | os.PathLike[str],
    actor: TanhGaussianActor,
    env_id: str,
    observation_space: Any,
    action_space: Any,
    algo: str,
    config: Mapping[str, Any],
    training: Mapping[str, Any],
    model: torch.nn.Module | None = None,
    increment_limit: float | None = None,
    outcomes: Mapping[str, torch.nn.Module] | None = None,
) -> Path:
    """Save a trained actor (and optionally its dynamics model) as one artifact.

    ``increment_limit`` marks an incremental policy (:mod:`dimctrl.envs.incremental`): its
    actor sees the robot's observation and previous action and outputs an increment; the
    observation and action recorded are the robot's. ``outcomes`` are a learned reward and
    termination (:mod:`dimctrl.models.outcomes`) by name, read back by :func:`load_outcomes`."""
    metadata = {
        "kind": "policy",
        "env_id": env_id,
        "algo": algo,
        "observation": BoxSpec.from_space(observation_space).to_dict(),
        "action": BoxSpec.from_space(action_space).to_dict(),
        "actor": {
            "class": "TanhGaussianActor",
            "hidden": list(actor.hidden),
            "log_std_bounds": list(actor.log_std_bounds),
        },
        "config": dict(config),
        "training": dict(training),
    }
    if increment_limit is not None:
        metadata["increments"] = {"limit": float(increment_limit)}
    weights: dict[str, Mapping[str, torch.Tensor]] = {"actor": actor.state_dict()}
    if model is not None:
        metadata["model"] = model_spec(model)
        weights["model"] = model.state_dict()
    _add_outcomes(metadata, weights, outcomes)
    return save_artifact(directory, weights, metadata)


def _add_outcomes(
    metadata: dict[str, Any], weights: dict[str, Mapping[str, torch.Tensor]], outcomes: Mapping[str, Any] | None
) -> None:
    if not outcomes:
        return
    metadata["outcomes"] = {
        name: {
            "class": type(m).__name__,
            "obs_dim": m.obs_dim,
            "action_dim": getattr(m, "action_dim", None),
            "hidden": list(m.hidden),
        }
        for name, m in outcomes.items()
    }
    weights.update({name: m.state_dict() for name, m in outcomes.items()})


def load_outcomes(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The learned reward and termination an artifact holds, by name (``reward``: a
    :class:`~dimctrl.models.outcomes.RewardModel`, ``termination``: a
    :class:`~dimctrl.models.outcomes.TerminationModel`); empty where it holds none.

    Raises
    ------
    ArtifactError
        If the artifact is corrupt or its outcome weights do not fit their record.
    """
    from dimctrl.models.outcomes import RewardModel, TerminationModel

    directory = artifact_dir(directory)
    meta = read_metadata(directory)
    out: dict[str, Any] = {}
    for name, spec in (meta.get("outcomes") or {}).items():
        try:
            if spec["class"] == "RewardModel":
                part: Any = RewardModel(spec["obs_dim"], spec["action_dim"], tuple(spec["hidden"]))
            elif spec["class"] == "TerminationModel":
                part = TerminationModel(spec["obs_dim"], tuple(spec["hidden"]))
            else:
                raise ArtifactError(f"{directory}: unknown outcome class {spec['class']!r}")
            part.load_state_dict(load_weights(directory, name, meta))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ArtifactError(f"{directory}: the '{name}' weights do not fit their record ({exc})") from exc
        out[name] = part.eval()
    return out


def model_spec(model: torch.nn.Module) -> dict[str, Any]:
    """What it takes to rebuild a dynamics model: its class, sizes and config."""
    from dimctrl.config import to_dict

    return {
        "class": type(model).__name__,
        "obs_dim": int(model.obs_dim),  # type: ignore[arg-type]
        "action_dim": int(model.action_dim),  # type: ignore[arg-type]
        "config": to_dict(model.config),
    }


def save_model(
    directory: str | os.PathLike[str],
    model: torch.nn.Module,
    env_id: str,
    training: Mapping[str, Any],
    outcomes: Mapping[str, torch.nn.Module] | None = None,
) -> Path:
    """Save a dynamics model on its own (``dimctrl fit-model``), with the learned reward and
    termination fitted beside it (``outcomes``, see :func:`load_outcomes`)."""
    meta = {"kind": "model", "env_id": env_id, "model": model_spec(model), "training": dict(training)}
    weights: dict[str, Mapping[str, torch.Tensor]] = {"model": model.state_dict()}
    _add_outcomes(meta, weights, outcomes)
    return save_artifact(directory, weights, meta)


def load_model(directory: str | os.PathLike[str], env_id: str | None = None) -> Any:
    """Load the dynamics model of an artifact (a DIM-SAC policy or a ``fit-model`` output).

    Returns
    -------
    IncrementalModel or ProbabilisticEnsemble
        In evaluation mode, with ``predict`` and ``linearize``.

    Raises
    ------
    ArtifactError
        If the artifact holds no model, is corrupt, or is for another environment.
    """
    from dimctrl.config import EnsembleConfig, ModelConfig, from_dict
    from dimctrl.models.ensemble import ProbabilisticEnsemble
    from dimctrl.models.incremental import IncrementalModel

    directory = artifact_dir(directory)
    meta = read_metadata(directory)
    spec = meta.get("model")
    if not isinstance(spec, dict):
        raise ArtifactError(f"{directory}: artifact holds no dynamics model (trained with --algo {meta.get('algo')})")
    if env_id is not None and meta.get("env_id") != env_id:
        raise ArtifactError(f"{directory}: model was trained for {meta.get('env_id')}, not for {env_id}")
    builders = {
        "IncrementalModel": lambda: IncrementalModel(
            spec["obs_dim"], spec["action_dim"], from_dict(ModelConfig, spec["config"])
        ),
        "ProbabilisticEnsemble": lambda: ProbabilisticEnsemble(
            spec["obs_dim"], spec["action_dim"], from_dict(EnsembleConfig, spec["config"])
        ),
    }
    if spec.get("class") not in builders:
        raise ArtifactError(f"{directory}: unknown model class {spec.get('class')!r}")
    try:
        model = builders[spec["class"]]()
        model.load_state_dict(load_weights(directory, "model", meta))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ArtifactError(f"{directory}: model weights do not fit the recorded model ({exc})") from exc
    return model.eval()


def artifact_dir(directory: str | os.PathLike[str]) -> Path:
    """An artifact folder, the ``policy/`` artifact inside a training run folder, or a shipped policy's name."""
    directory = resolve_artifact_path(directory)
    if not (directory / METADATA).exists() and (directory / "policy" / METADATA).exists():
        return directory / "policy"
    return directory


def load_policy(directory: str | os.PathLike[str], env_id: str | None = None) -> Policy:
    """Load a policy artifact.

    Parameters
    ----------
    directory : path
        The artifact folder (or a training run folder holding ``policy/``).
    env_id : str, optional
        If given, the artifact must have been trained for this environment.

    Raises
    ------
    ArtifactError
        If the artifact is missing, corrupt, of an unknown version, for another
        environment, or its weights do not fit the recorded architecture.
    """
    directory = artifact_dir(directory)
    meta = read_metadata(directory)
    try:
        obs_spec = BoxSpec.from_dict(meta["observation"])
        action_spec = BoxSpec.from_dict(meta["action"])
        arch = meta["actor"]
        hidden, bounds = tuple(int(h) for h in arch["hidden"]), tuple(float(b) for b in arch["log_std_bounds"])
        artifact_env = str(meta["env_id"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{directory / METADATA}: incomplete policy metadata ({exc!r})") from exc
    if env_id is not None and env_id != artifact_env:
        raise ArtifactError(f"{directory}: policy was trained for {artifact_env}, not for {env_id}")
    low, high = action_spec.low, action_spec.high
    if len(action_spec.shape) != 1 or not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        raise ArtifactError(f"{directory / METADATA}: action bounds must be finite with low < high, got {low} / {high}")
    limit = _increment_limit(directory, meta)
    inputs = obs_spec.shape[0] + (action_spec.shape[0] if limit is not None else 0)
    actor = TanhGaussianActor(inputs, action_spec.shape[0], hidden, bounds)  # type: ignore[arg-type]
    state = load_weights(directory, "actor", meta)
    try:
        actor.load_state_dict(state)
    except RuntimeError as exc:
        raise ArtifactError(f"{directory}: actor weights do not fit the recorded architecture ({exc})") from exc
    return Policy(actor, obs_spec, action_spec, meta, increment_limit=limit)


def _increment_limit(directory: Path, meta: dict[str, Any]) -> float | None:
    """An incremental policy's limit per step (None for an absolute policy)."""
    spec = meta.get("increments")
    if spec is None:
        return None
    limit = spec.get("limit") if isinstance(spec, dict) else None
    if not isinstance(limit, int | float) or not 0.0 < float(limit) <= 1.0:
        raise ArtifactError(f"{directory / METADATA}: 'increments' must hold a limit in (0, 1], got {spec!r}")
    return float(limit)


def _add_part(
    directory: str | os.PathLike[str], part: str, module: torch.nn.Module, training: Mapping[str, Any]
) -> Path:
    """Add (or replace) one fitted part of an existing policy artifact: its weights, and its
    spec and the fit's report under the metadata key ``part``; the other parts are kept.
    Written atomically, as :func:`save_artifact` writes."""
    directory = artifact_dir(directory)
    meta = read_metadata(directory)
    weights = {name: load_weights(directory, name, meta) for name in meta.get("files", {}) if name != part}
    spec = module.spec()  # type: ignore[operator]
    if meta.get("env_id") != spec["env_id"]:
        raise ArtifactError(f"{directory}: artifact is for {meta.get('env_id')}, the {part} for {spec['env_id']}")
    weights[part] = module.state_dict()
    kept = {k: v for k, v in meta.items() if k not in ("files", "metadata_sha256", "format", "format_version")}
    return save_artifact(directory, weights, {**kept, part: {**spec, "training": dict(training)}})


def _part_spec(directory: Path, part: str, env_id: str | None, command: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The metadata and the spec of an artifact's fitted part, checked to exist and to be for ``env_id``."""
    meta = read_metadata(directory)
    spec, words = meta.get(part), part.replace("_", " ")
    if not isinstance(spec, dict):
        raise ArtifactError(f"{directory}: artifact holds no {words} (add one with dimctrl {command})")
    if env_id is not None and spec.get("env_id") != env_id:
        raise ArtifactError(f"{directory}: {words} was fitted for {spec.get('env_id')}, not for {env_id}")
    return meta, spec


def save_state_twin(directory: str | os.PathLike[str], twin: torch.nn.Module, training: Mapping[str, Any]) -> Path:
    """Add a learned state twin (``dimctrl fit-twin``) to an existing policy artifact.

    The artifact's other parts and metadata are kept; the metadata gain ``state_twin`` (its
    spec and the fit's report). Written atomically, as :func:`save_artifact` writes.
    """
    return _add_part(directory, "state_twin", twin, training)


def save_value(directory: str | os.PathLike[str], value: torch.nn.Module, training: Mapping[str, Any]) -> Path:
    """Add the policy's value function (``dimctrl fit-value``) to an existing policy artifact
    (kept as :func:`save_state_twin` keeps the rest; metadata key ``value``)."""
    return _add_part(directory, "value", value, training)


def load_value(directory: str | os.PathLike[str], env_id: str | None = None) -> Any:
    """The policy's value function of an artifact (:class:`~dimctrl.models.value.ValueFunction`).

    Raises
    ------
    ArtifactError
        If the artifact holds none (fit one with ``dimctrl fit-value``), is corrupt, or is for
        another environment.
    """
    from dimctrl.models.value import ValueFunction

    directory = artifact_dir(directory)
    meta, spec = _part_spec(directory, "value", env_id, "fit-value")
    try:
        value = ValueFunction(
            str(spec["env_id"]), int(spec["obs_dim"]), tuple(int(h) for h in spec["hidden"]), float(spec["gamma"])
        )
        value.load_state_dict(load_weights(directory, "value", meta))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ArtifactError(f"{directory}: value weights do not fit the recorded value function ({exc})") from exc
    return value.eval()


def load_state_twin(directory: str | os.PathLike[str], env_id: str | None = None) -> Any:
    """The learned state twin of an artifact (:class:`~dimctrl.models.state_twin.StateTwin`).

    Raises
    ------
    ArtifactError
        If the artifact holds none (fit one with ``dimctrl fit-twin``), is corrupt, or is for
        another environment.
    """
    from dimctrl.models.state_twin import StateTwin

    directory = artifact_dir(directory)
    meta, spec = _part_spec(directory, "state_twin", env_id, "fit-twin")
    try:
        twin = StateTwin(
            str(spec["env_id"]), int(spec["obs_dim"]), int(spec["state_dim"]), int(spec["action_dim"]),
            int(spec["nq"]), tuple(int(h) for h in spec["hidden"]),
        )  # fmt: skip
        twin.load_state_dict(load_weights(directory, "state_twin", meta))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ArtifactError(f"{directory}: state twin weights do not fit the recorded twin ({exc})") from exc
    return twin.eval()
