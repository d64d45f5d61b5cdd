"""Where the shipped policies and scenarios live, in a wheel and in a source checkout.

The repository keeps ``policies/`` and ``scenarios/`` at its top level. A wheel carries
them inside the package as ``dimctrl/_shipped/policies`` and ``dimctrl/_shipped/scenarios``
(the build maps them there, see ``pyproject.toml``), found through
:mod:`importlib.resources`; an editable install or a checkout on ``sys.path`` has no such
folder and uses the top-level ones beside the package.

A shipped policy can be named by its folder name alone (``"dim-sac-Hopper-v5"``) wherever
an artifact path is taken; a path that exists always wins over a shipped name.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

_BUNDLED = "_shipped"
_CHECKOUT = Path(__file__).resolve().parent.parent


def _shipped(kind: str) -> Path | None:
    bundled = resources.files("dimctrl") / _BUNDLED / kind
    if bundled.is_dir():
        return Path(str(bundled))
    checkout = _CHECKOUT / kind
    return checkout if checkout.is_dir() else None


def shipped_scenarios_dir() -> Path | None:
    """The folder of the shipped scenario files (None in an installation without them)."""
    return _shipped("scenarios")


def shipped_policies_dir() -> Path | None:
    """The folder of the shipped policy artifacts (None in an installation without them)."""
    return _shipped("policies")


def shipped_policies() -> dict[str, Path]:
    """Shipped policy artifacts by name (folder name), sorted."""
    root = shipped_policies_dir()
    if root is None:
        return {}
    return {p.name: p for p in sorted(root.iterdir()) if (p / "metadata.json").is_file()}


def shipped_policy(name: str) -> Path:
    """The folder of the shipped policy ``name``.

    Raises
    ------
    KeyError
        If no shipped policy has that name.
    """
    return shipped_policies()[name]


def is_shipped_policy(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is (inside) a policy shipped with dimctrl, which no command may change."""
    root = shipped_policies_dir()
    if root is None:
        return False
    try:
        Path(path).resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def resolve_artifact_path(path: str | os.PathLike[str]) -> Path:
    """``path`` itself where it exists or names no shipped policy, else the shipped policy.

    A bare name (no folder separator) that does not exist as a path is looked up among
    the shipped policies; so is ``policies/NAME``, the checkout-relative form the
    documentation uses, when run outside a checkout.
    """
    p = Path(path)
    if p.exists():
        return p
    shipped = shipped_policies()
    if len(p.parts) == 1 and p.name in shipped:
        return shipped[p.name]
    if len(p.parts) == 2 and p.parts[0] == "policies" and p.name in shipped:
        return shipped[p.name]
    return p


def shown_path(path: str | os.PathLike[str] | None) -> str | None:
    """A path for results and logs, free of this machine's folders.

    Shipped policies are shown by name; paths inside the working directory relative to it;
    anything else as given.
    """
    if path is None:
        return None
    p = resolve_artifact_path(path).resolve()
    for name, folder in shipped_policies().items():
        if p == folder.resolve():
            return name
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
