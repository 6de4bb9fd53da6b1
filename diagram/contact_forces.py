"""One walk over a plant's contact results, for everything that weighs contact forces.

The reach, the hand, the contact monitor and the benchmark rigs each ask the same question of
``ContactResults``: which point contacts join one of *these* bodies to a body that is not the
robot's, how deep, how hard. ``contacts_between`` answers it once; the sums and maxima each
caller needs are one line over its result.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import ContactResults


@dataclass(frozen=True)
class Contact:
    """One point contact between one of the asked-for bodies and an outside body."""
    body: int          # BodyIndex (as int) of the asked-for body
    other: int         # BodyIndex (as int) of the body it touches
    depth: float       # penetration (m)
    force: float       # |contact force| (N)
    point: tuple = ()  # the contact point in world (m)
    normal: tuple = ()  # unit, world: the way ``body`` moves out of ``other``


def contacts_between(results: ContactResults, bodies: Iterable[int],
                     exclude: Iterable[int] = ()) -> list[Contact]:
    """Every point contact of ``results`` between a body of ``bodies`` and a body that is in
    neither ``bodies`` nor ``exclude`` (usually the robot's own bodies: the arm touching the
    robot is self-contact, not an object). Indices may be BodyIndex or int."""
    mine = {int(b) for b in bodies}
    skip = mine | {int(b) for b in exclude}
    out = []
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        a, b = int(info.bodyA_index()), int(info.bodyB_index())
        away = np.asarray(info.point_pair().nhat_BA_W, float)     # from B into A
        if b in mine and a not in mine:
            a, b, away = b, a, -away
        if a not in mine or b in skip:
            continue
        out.append(Contact(a, b, float(info.point_pair().depth),
                           float(np.linalg.norm(info.contact_force())),
                           tuple(float(c) for c in info.contact_point()),
                           tuple(float(c) for c in away)))
    return out


def total_force(results: ContactResults, bodies: Iterable[int],
                exclude: Iterable[int] = ()) -> float:
    """|F| summed over ``contacts_between(results, bodies, exclude)`` (N)."""
    return sum(c.force for c in contacts_between(results, bodies, exclude))
