"""Moved to :mod:`dimctrl.robot.simulator` and :mod:`dimctrl.robot.layouts`; kept so that
imports of the old place go on working."""

from dimctrl.robot.layouts import LAYOUTS
from dimctrl.robot.simulator import BatchSimulator, can_collide

__all__ = ["LAYOUTS", "BatchSimulator", "can_collide"]
