"""Planning metrics, torchmetrics ``Metric``s with sum/count states (they reduce across processes).

- :class:`PlanningL2`: L2 at 1/2/3 s, ST-P3 (mean up to t) and UniAD (at t) protocols.
- :class:`CollisionRate`: ego box vs GT agent boxes, ST-P3 / UniAD / any-up-to-t.
- :class:`PDMSLocal`: "PDMS-style, local" NC, DAC, TTC, comfort, EP and score (not official NAVSIM).

Poses are ``(B, F, 3)`` x, y (m), heading (rad) in the anchor ego frame every ``step_s`` (0.5 s).
"""

from drivelaw.metrics.planning.collision import CollisionRate
from drivelaw.metrics.planning.comfort import ComfortBounds
from drivelaw.metrics.planning.geometry import EgoShape, boxes_overlap, collisions_per_step
from drivelaw.metrics.planning.l2 import PlanningL2, l2_per_step
from drivelaw.metrics.planning.pdms_local import PDMSLocal, pdms_local_per_scene

__all__ = [
    "CollisionRate",
    "ComfortBounds",
    "EgoShape",
    "PDMSLocal",
    "PlanningL2",
    "boxes_overlap",
    "collisions_per_step",
    "l2_per_step",
    "pdms_local_per_scene",
]
