"""The system that fills a TransformBuffer: ``StampedTransformStore`` samples named
MultibodyPlant frames every period into one buffer (transform_buffer.py), held in the store's
abstract state and published on its ``transforms`` port.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import NamedTuple

from pydrake.common.value import Value
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, FrameIndex
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    EventStatus,
    InputPort,
    LeafSystem,
    OutputPort,
    State,
    ValueProducer,
)

from diagram.systems.transform_buffer import STAMP_TOLERANCE, TransformBuffer, TransformError

# TransformError stays importable from here: diagram/page_publisher.py imports it so.
__all__ = ["StampedTransformStore", "TransformError"]

# The system


class _Edge(NamedTuple):
    parent: str  # published names
    child: str
    frame_P: Frame  # plant frames
    frame_C: Frame
    static: bool


def _plant_frame(plant: MultibodyPlant, name: str, published: str) -> Frame:
    if plant.HasFrameNamed(name):
        try:
            return plant.GetFrameByName(name)
        except RuntimeError as e:  # the name exists in several model instances
            raise ValueError(
                f"plant frame name {name!r} (for {published!r}) is ambiguous: {e}") from e
    known = sorted({plant.get_frame(FrameIndex(i)).name() for i in range(plant.num_frames())})
    raise ValueError(f"plant has no frame named {name!r} (for published frame {published!r}); "
                     f"known frames: {', '.join(known)}")


class StampedTransformStore(LeafSystem):
    """Records X_parent_child of named plant frames every ``period`` into a TransformBuffer.

    .. pydrake_system::

        name: StampedTransformStore
        input_ports:
        - robot_state
        output_ports:
        - transforms

    ``robot_state`` is the plant's full state [q; v] (``plant.get_state_output_port()``).
    ``tree`` maps each published frame name to (parent published name, plant frame name), e.g.
    ``{"pelvis": ("world", "pelvis"), "head": ("pelvis", "head")}``; the published root
    ``"world"`` is ``plant.world_frame()``. An initialization event records every edge, then a
    periodic unrestricted update (offset 0) one sample per moving edge every ``period`` s, doing
    nothing at the instant initialization recorded; each edge keeps ``cache_duration`` s. Edges
    whose child is named in ``static`` are recorded once, at initialization, as static transforms.

    ``transforms`` is the TransformBuffer held in the abstract state. Treat it as read-only: it is
    never modified after it has been handed out (each update writes into a fresh copy), so a
    consumer may keep it, but must not mutate it.
    """

    def __init__(self, *, plant: MultibodyPlant, tree: Mapping[str, tuple[str, str]],
                 period: float = 0.01, cache_duration: float = 10.0,
                 static: Iterable[str] = ()) -> None:
        super().__init__()
        if not plant.is_finalized():
            raise ValueError("plant must be finalized before building a StampedTransformStore")
        if not (period > 0.0 and math.isfinite(period)):
            raise ValueError(f"period={period!r} must be a positive number of seconds")
        if not cache_duration > 0.0:
            raise ValueError(f"cache_duration={cache_duration!r} must be > 0 s")
        self._plant = plant
        self._edges = self._make_edges(
            plant, dict(tree), frozenset((static,) if isinstance(static, str) else static))
        self._moving = tuple(edge for edge in self._edges if not edge.static)

        self._robot_state_port = self.DeclareVectorInputPort(
            "robot_state", plant.num_multibody_states())
        # Scratch plant Context lives in a cache entry, so nothing mutable sits in members.
        self._plant_context = self.DeclareCacheEntry(
            description="plant context at robot_state",
            value_producer=ValueProducer(
                allocate=lambda: Value[object](plant.CreateDefaultContext()),
                calc=self._calc_plant_context),
            prerequisites_of_calc={self.input_port_ticket(self._robot_state_port.get_index())})
        self._buffer_index = self.DeclareAbstractState(
            Value[object](TransformBuffer(cache_duration)))
        self._transforms_port = self.DeclareAbstractOutputPort(
            "transforms", alloc=lambda: Value[object](None), calc=self._calc_transforms,
            prerequisites_of_calc={self.abstract_state_ticket(self._buffer_index)})
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        if self._moving:
            self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._record)

    @staticmethod
    def _make_edges(plant: MultibodyPlant, tree: dict[str, tuple[str, str]],
                    static: frozenset[str]) -> tuple[_Edge, ...]:
        if not tree:
            raise ValueError("tree must name at least one frame")
        if "world" in tree:
            raise ValueError("'world' is the root (plant.world_frame()); it cannot be a tree key")
        unknown_static = sorted(static - tree.keys())
        if unknown_static:
            raise ValueError(f"static={unknown_static} are not frames of tree {sorted(tree)}")
        for child, value in tree.items():
            if not (isinstance(value, tuple | list) and len(value) == 2):
                raise ValueError(f"tree[{child!r}]={value!r} must be (parent published name, "
                                 "plant frame name)")
            if value[0] != "world" and value[0] not in tree:
                raise ValueError(f"parent {value[0]!r} of {child!r} must be 'world' or one of "
                                 f"{sorted(tree)}")
        for child in tree:  # every chain must end at world
            f, steps = child, 0
            while f != "world":
                f, steps = tree[f][0], steps + 1
                if steps > len(tree):
                    raise ValueError(f"tree has a loop through {child!r}; chains must end at world")
        frames = {"world": plant.world_frame()}
        frames.update({c: _plant_frame(plant, name, c) for c, (_, name) in tree.items()})
        return tuple(_Edge(parent, child, frames[parent], frames[child], child in static)
                     for child, (parent, _) in tree.items())

    def robot_state_input_port(self) -> InputPort:
        return self._robot_state_port

    def transforms_output_port(self) -> OutputPort:
        return self._transforms_port

    def _calc_plant_context(self, context: Context, value: Value) -> None:
        plant_context = value.get_mutable_value()
        self._plant.SetPositionsAndVelocities(plant_context, self._robot_state_port.Eval(context))

    def _initialize(self, context: Context, state: State) -> EventStatus:
        self._write(context, state, self._edges)
        return EventStatus.Succeeded()

    def _record(self, context: Context, state: State) -> EventStatus:
        held, edge = context.get_abstract_state(self._buffer_index).get_value(), self._moving[0]
        if held.has_frame(edge.child):  # at the instant initialization recorded: nothing to do
            newest = held.time_range(edge.parent, edge.child)[1]
            if abs(context.get_time() - newest) <= STAMP_TOLERANCE:
                return EventStatus.DidNothing()
        self._write(context, state, self._moving)
        return EventStatus.Succeeded()

    def _write(self, context: Context, state: State, edges: tuple[_Edge, ...]) -> None:
        value = state.get_mutable_abstract_state(self._buffer_index)
        buffer = value.get_mutable_value()
        if buffer is context.get_abstract_state(self._buffer_index).get_value():
            # Drake's Value[object] deep-copies on SetFrom, so the State it hands an unrestricted
            # update never shares the Context's buffer; copy here should that ever change.
            buffer = buffer.__deepcopy__({})
            value.set_value(buffer)
        plant_context = self._plant_context.Eval(context)
        t = context.get_time()
        for edge in edges:
            X = self._plant.CalcRelativeTransform(plant_context, edge.frame_P, edge.frame_C)
            if edge.static:
                buffer.set_static_transform(edge.parent, edge.child, X)
            else:
                buffer.set_transform(edge.parent, edge.child, t, X)

    def _calc_transforms(self, context: Context, output: Value) -> None:
        # The state's own object, not a copy: it is never mutated in place after this, since
        # every unrestricted update works on a State filled by Value[object].SetFrom (a deep
        # copy) and applying it replaces the Context's object by another. Consumers: read-only.
        output.set_value(context.get_abstract_state(self._buffer_index).get_value())

    @staticmethod
    def AddToBuilder(builder: DiagramBuilder, *, plant: MultibodyPlant,
                     tree: Mapping[str, tuple[str, str]], period: float = 0.01,
                     cache_duration: float = 10.0, static: Iterable[str] = (),
                     name: str = "transforms") -> StampedTransformStore:
        """Adds a store named ``name``, connects the plant's state output to it, returns it."""
        store = builder.AddSystem(StampedTransformStore(
            plant=plant, tree=tree, period=period, cache_duration=cache_duration, static=static))
        store.set_name(name)
        builder.Connect(plant.get_state_output_port(), store.robot_state_input_port())
        return store
