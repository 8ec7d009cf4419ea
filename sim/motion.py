"""How far the simulated subject moves between instants: what a sync error costs in the picture.

A shot's cameras expose at slightly different true instants; the subject's fastest-moving part
then sits at different places in different photos. These functions measure it on the truth:
the world positions of the person's skin joints (``sim.person.joint_positions_world``: the
animation plus the scripted path and heading), straight-line displacement between two instants,
the maximum over the joints, in millimetres. The cylinder does not move: 0.
"""

from __future__ import annotations

import numpy as np

from sim.person import joint_positions_world, load_person
from sim.scene import SimScene

NS_PER_MS = 1_000_000


def fastest_joint_travel_mm(scene: SimScene, t_a_ns: int, t_b_ns: int) -> float:
    """Largest displacement of any skin joint between two true instants, mm (0 for the cylinder).

    Args:
        scene: the simulated scene (its ``subject`` and ``motion_speed``).
        t_a_ns, t_b_ns: true instants, ns since the epoch (either order).

    Returns:
        max over the joints of ``|p_j(t_b) - p_j(t_a)|`` in millimetres (straight line, not the
        path length between the instants: what two photos taken at those instants disagree by).
    """
    if scene.subject != "person" or int(t_a_ns) == int(t_b_ns):
        return 0.0
    model = load_person()
    a = joint_positions_world(int(t_a_ns), scene.motion_speed, model)
    b = joint_positions_world(int(t_b_ns), scene.motion_speed, model)
    return float(np.linalg.norm(b - a, axis=1).max() * 1000.0)


def joint_travel_for_spread_mm(scene: SimScene, spread_ms: float, t_ns: int) -> float:
    """What an exposure spread would cost at an instant: the fastest joint's travel over it, mm.

    Args:
        scene: the simulated scene.
        spread_ms: the spread between the earliest and the latest exposure, milliseconds (>= 0;
            e.g. the paper's 15.77 ms).
        t_ns: the true instant the spread is centred on (ns since the epoch).

    Returns:
        ``fastest_joint_travel_mm(scene, t - spread / 2, t + spread / 2)`` (0 for the cylinder).
    """
    if spread_ms < 0:
        raise ValueError(f"spread_ms must be >= 0, got {spread_ms}")
    half_ns = int(round(spread_ms * NS_PER_MS / 2.0))
    return fastest_joint_travel_mm(scene, int(t_ns) - half_ns, int(t_ns) + half_ns)
