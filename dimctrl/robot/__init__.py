"""The robot as the controllers see it: its description and the things that step it."""

from dimctrl.robot.description import Observer, Robot
from dimctrl.robot.simulator import BatchSimulator

__all__ = ["BatchSimulator", "Observer", "Robot"]
