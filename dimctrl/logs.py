"""The library's log, and MuJoCo's warnings routed into it.

dimctrl reports what a user should know but that is no error (a sweep record that is not
used, a simulation gone unstable) as warnings on the ``dimctrl`` logger; the command line
prints them as ``warning: ...`` lines. MuJoCo's own warnings ("Nan, Inf or huge value in
QACC ...") would otherwise be printed and appended to a ``MUJOCO_LOG.TXT`` in whatever folder
the process runs in; once dimctrl is imported they go to the ``dimctrl.mujoco`` logger
instead, unless the program installed its own handler first
(``mujoco.set_mju_user_warning``).
"""

from __future__ import annotations

import logging

import mujoco

log = logging.getLogger("dimctrl")


def _mujoco_warning(message: str) -> None:
    logging.getLogger("dimctrl.mujoco").warning("MuJoCo: %s", message.strip())


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to the ``dimctrl.mujoco`` logger (not to ``MUJOCO_LOG.TXT``),
    unless a handler is installed already."""
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)
