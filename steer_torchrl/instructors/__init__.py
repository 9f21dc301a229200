"""Instructors: stand-ins for the human. They may read truth; they produce only keys and labels."""

from steer_torchrl.instructors.scripted import DriverConfig, ScriptedDriver

__all__ = ["DriverConfig", "ScriptedDriver"]
