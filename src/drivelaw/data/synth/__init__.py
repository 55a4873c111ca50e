"""Procedural synthetic driving world: roads, traffic rules and a perspective camera.

:func:`make_scene` is the entry point; :mod:`.world` lays out roads, the light and the traffic,
:mod:`.dynamics` drives the vehicles (both pure numpy), :mod:`.events` names what set the ego's
motion, :mod:`.render` draws the front camera (OpenCV).
"""

from drivelaw.data.synth.scene import SyntheticScene, make_scene

__all__ = ["SyntheticScene", "make_scene"]
