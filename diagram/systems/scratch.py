"""Scratch plant Contexts for systems that evaluate kinematics or dynamics of the plant at
their input state."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem, ValueProducer


def declare_scratch_plant_context(system: LeafSystem, plant: MultibodyPlant):
    """A cache entry holding a plant Context for scratch computations (Drake's idiom: scratch
    data lives in the system's Context, not in a Python member)."""
    return system.DeclareCacheEntry(
        description="scratch plant context",
        value_producer=ValueProducer(
            allocate=lambda: AbstractValue.Make(plant.CreateDefaultContext()),
            calc=lambda context, value: None),
        prerequisites_of_calc={system.nothing_ticket()})


def scratch_context(cache_entry, context):
    """The plant Context held in ``cache_entry`` of ``context`` (mutable scratch)."""
    return cache_entry.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
