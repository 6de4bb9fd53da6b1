"""A time-travel TransformBuffer: a tf-style frame tree whose edges keep a short history of
poses, so a point captured at time t can be moved into another frame as the robot stood at t.
Pure Python and Drake maths (no system); ``StampedTransformStore`` (transform_store.py) fills
one from the plant.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from operator import itemgetter
from typing import NamedTuple

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from diagram.types import Header, PointStamped

__all__ = [
    "STAMP_TOLERANCE",
    "ConnectivityError",
    "ExtrapolationError",
    "FrameNotFoundError",
    "TransformBuffer",
    "TransformError",
]

STAMP_TOLERANCE = 1e-9
"""Seconds within which two stamps are the same time; the one time slack of this module.

A stamp within it of a held sample *is* that sample (``set_transform`` replaces its pose,
``lookup`` returns it exactly), an edge covers [oldest - tol, newest + tol], and pruning keeps
samples down to ``newest - cache_duration - tol``. Stamps are float seconds, and Drake's event
times ``offset + k * period`` differ from ``k * period`` computed elsewhere by a few ulps; 1 ns
absorbs that and is far below any sampling period.
"""


# --------------------------------------------------------------------------------------------
# Errors


class TransformError(LookupError):
    """A lookup that cannot be answered; carries the frames and the stamp asked for."""

    def __init__(self, message: str, *, target: str | None = None, source: str | None = None,
                 stamp: float | None = None) -> None:
        super().__init__(message)
        self.target, self.source, self.stamp = target, source, stamp


class ExtrapolationError(TransformError):
    """The stamp lies outside the interval held by an edge of the chain (too old or too new).

    ``edge`` is (parent, child) of the first edge that does not cover the stamp and
    ``available`` the [oldest, newest] stamps it holds.
    """

    def __init__(self, message: str, *, edge: tuple[str, str] | None = None,
                 available: tuple[float, float] | None = None, **kwargs) -> None:
        super().__init__(message, **kwargs)
        self.edge, self.available = edge, available


class FrameNotFoundError(TransformError):
    """A frame named in the request is not in the buffer."""


class ConnectivityError(TransformError):
    """The two frames are in different trees (no common ancestor)."""


def _format_times(*values: float) -> list[str]:
    """Seconds with 3 decimals, or more if 3 would print distinct values alike."""
    for decimals in (3, 6, 9):
        texts = [f"{v:.{decimals}f}" for v in values]
        if len(set(texts)) == len(set(values)):
            break
    return texts


def _request(source: str, target: str, stamp: float | None) -> str:
    when = "the latest common time" if stamp is None else f"t={_format_times(stamp)[0]} s"
    return f"cannot transform {source!r} into {target!r} at {when}"


# --------------------------------------------------------------------------------------------
# Edge values: a history of stamped poses, or one static pose


def _interpolate(X0: RigidTransform, X1: RigidTransform, s: float) -> RigidTransform:
    """X0 at s=0 to X1 at s=1: translation linearly, rotation by Eigen's slerp (shortest arc)."""
    q = X0.rotation().ToQuaternion().slerp(s, X1.rotation().ToQuaternion())
    p0 = X0.translation()
    return RigidTransform(RotationMatrix(q), p0 + s * (X1.translation() - p0))


_stamp = itemgetter(0)


def _last_stamp(chunk: tuple) -> float:
    return chunk[-1][0]


class _History:
    """One edge's samples (stamp, X_parent_child), oldest first, in chunks of about CHUNK.

    Never modified: ``insert`` returns a new history sharing every chunk it did not rewrite, so
    copying a TransformBuffer (Drake copies abstract state twice per unrestricted update) copies
    no samples, and an insert costs a few tuples of ~CHUNK items. No two stamps held are within
    STAMP_TOLERANCE of each other.
    """

    CHUNK = 32
    __slots__ = ("chunks",)
    oldest = property(lambda self: self.chunks[0][0][0] if self.chunks else math.inf)
    newest = property(lambda self: self.chunks[-1][-1][0] if self.chunks else -math.inf)

    def __init__(self, chunks: tuple[tuple[tuple[float, RigidTransform], ...], ...] = ()):
        self.chunks = chunks  # none of them empty

    def __len__(self) -> int:
        return sum(map(len, self.chunks))

    def _find(self, stamp: float) -> tuple[int, int]:
        """(chunk, index) of the first sample at or after ``stamp``; (len(chunks), 0) if none."""
        c = bisect_left(self.chunks, stamp, key=_last_stamp)
        return c, (bisect_left(self.chunks[c], stamp, key=_stamp) if c < len(self.chunks) else 0)

    def insert(self, stamp: float, X: RigidTransform, max_age: float) -> _History:
        """This history with the sample put in time order (or replacing the pose of the one held
        within STAMP_TOLERANCE), less the samples older than ``newest - max_age``."""
        chunks, sample = self.chunks, (stamp, X)
        c, i = self._find(stamp - STAMP_TOLERANCE)
        if c == len(chunks):  # the newest sample, the common case
            if chunks and len(chunks[-1]) < self.CHUNK:
                chunks = (*chunks[:-1], (*chunks[-1], sample))
            else:
                chunks = (*chunks, (sample,))
        else:
            chunk = chunks[c]
            if chunk[i][0] <= stamp + STAMP_TOLERANCE:  # the same time: the stamp held stays
                chunk = (*chunk[:i], (chunk[i][0], X), *chunk[i + 1:])
            else:  # older than the newest: in between
                chunk = (*chunk[:i], sample, *chunk[i:])
            halves = (chunk[:self.CHUNK], chunk[self.CHUNK:]) if len(chunk) > 2 * self.CHUNK \
                else (chunk,)
            chunks = (*chunks[:c], *halves, *chunks[c + 1:])
        new = _History(chunks)
        cutoff = new.newest - max_age - STAMP_TOLERANCE
        if new.oldest < cutoff:
            c, i = new._find(cutoff)
            new.chunks = (chunks[c][i:], *chunks[c + 1:])
        return new

    def at(self, stamp: float) -> RigidTransform:
        """The pose at ``stamp`` in [oldest - tol, newest + tol]: the sample held within
        STAMP_TOLERANCE itself, else interpolated between the two samples around it."""
        c, i = self._find(stamp - STAMP_TOLERANCE)
        t1, X1 = self.chunks[c][i]
        if t1 <= stamp + STAMP_TOLERANCE:
            return X1
        t0, X0 = self.chunks[c][i - 1] if i else self.chunks[c - 1][-1]
        return _interpolate(X0, X1, (stamp - t0) / (t1 - t0))

    def stamps(self) -> np.ndarray:
        return np.array([t for chunk in self.chunks for t, _ in chunk], dtype=float)


class _Static(NamedTuple):
    """A static edge: one pose, valid at all times."""

    X: RigidTransform
    oldest = -math.inf
    newest = math.inf

    def at(self, stamp: float | None) -> RigidTransform:
        return self.X

    def stamps(self) -> np.ndarray:
        return np.empty(0)


def _copy(X: RigidTransform) -> RigidTransform:
    """A private copy of X (the caller may change theirs afterwards)."""
    if not isinstance(X, RigidTransform):
        raise TypeError(f"expected a pydrake.math.RigidTransform, got {type(X).__name__}")
    return RigidTransform(X)


# --------------------------------------------------------------------------------------------
# The frame graph


class TransformBuffer:
    """A tree of frames (each child has one parent) with a time cache of X_parent_child per edge.

    ``lookup(target, source, stamp)`` returns X_target_source, chaining through the nearest
    common ancestor and interpolating each edge at ``stamp`` (never extrapolating); ``stamp=None``
    means the latest time every non-static edge of the chain knows. Samples may arrive out of
    order (as from an external publisher) and are kept in time order; those older than
    ``newest - cache_duration`` on an edge are dropped. Stamps within STAMP_TOLERANCE are equal.

    Copying is cheap (edge histories are immutable and shared), as a Drake abstract state needs.
    """

    def __init__(self, cache_duration: float = 10.0) -> None:
        if not cache_duration > 0.0:
            raise ValueError(f"cache_duration={cache_duration!r} must be > 0 s")
        self._cache_duration = float(cache_duration)
        self._parent: dict[str, str] = {}  # child -> parent
        self._cache: dict[str, _History | _Static] = {}  # child -> X_parent_child
        self._frames: set[str] = set()

    @property
    def cache_duration(self) -> float:
        return self._cache_duration

    # ---- writing

    def set_transform(self, parent: str, child: str, stamp: float,
                      X_parent_child: RigidTransform) -> None:
        """Record X_parent_child at ``stamp`` (s). A stamp older than the edge's newest goes in
        time order; one older than the edge keeps (newest - cache_duration) is refused."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be finite")
        X = _copy(X_parent_child)
        history = self._edge(parent, child, _History)
        if stamp < history.newest - self._cache_duration - STAMP_TOLERANCE:
            raise ValueError(
                f"stamp={stamp!r} s on edge {parent}->{child} is older than the edge keeps: the "
                f"newest held ({history.newest!r} s) less cache_duration={self._cache_duration!r}"
            )
        self._cache[child] = history.insert(stamp, X, self._cache_duration)

    def set_static_transform(self, parent: str, child: str, X_parent_child: RigidTransform) -> None:
        """Record X_parent_child valid at all times (replaces an earlier static value)."""
        X = _copy(X_parent_child)
        self._edge(parent, child, _Static)
        self._cache[child] = _Static(X)

    def _edge(self, parent: str, child: str, kind: type) -> _History | _Static:
        """The value of edge parent->child, which is created empty if new; checks the tree."""
        cache = self._cache.get(child)
        if cache is not None:
            if self._parent[child] != parent:
                raise ValueError(
                    f"frame {child!r} already has parent {self._parent[child]!r}; cannot give it "
                    f"parent {parent!r} (each frame has exactly one parent)")
            if not isinstance(cache, kind):
                kinds = {_History: "time-stamped", _Static: "static"}
                raise ValueError(f"edge {parent}->{child} is {kinds[type(cache)]}; it cannot be "
                                 f"given a {kinds[kind]} value")
            return cache
        for name in (parent, child):
            if not isinstance(name, str) or not name:
                raise ValueError(f"frame name {name!r} must be a non-empty str")
        if parent == child:
            raise ValueError(f"frame {child!r} cannot be its own parent")
        f = parent
        while f in self._parent:
            f = self._parent[f]
            if f == child:
                raise ValueError(f"edge {parent}->{child} would close a loop: {child!r} is an "
                                 f"ancestor of {parent!r}")
        self._parent[child] = parent
        self._cache[child] = cache = _History() if kind is _History else _Static(RigidTransform())
        self._frames.update((parent, child))
        return cache

    # ---- reading

    def frames(self) -> list[str]:
        """Every frame name, sorted."""
        return sorted(self._frames)

    def has_frame(self, frame: str) -> bool:
        return frame in self._frames

    def parent(self, frame: str) -> str | None:
        """The parent of ``frame``, or None for a root."""
        if frame not in self._frames:
            raise FrameNotFoundError(f"frame {frame!r} is unknown", source=frame)
        return self._parent.get(frame)

    def edges(self) -> list[tuple[str, str]]:
        """(parent, child) of every edge, in insertion order."""
        return [(parent, child) for child, parent in self._parent.items()]

    def is_static(self, parent: str, child: str) -> bool:
        return isinstance(self._cache_of(parent, child), _Static)

    def time_range(self, parent: str, child: str) -> tuple[float, float]:
        """(oldest, newest) stamp held on the edge; (-inf, inf) for a static edge."""
        cache = self._cache_of(parent, child)
        return cache.oldest, cache.newest

    def stamps(self, parent: str, child: str) -> np.ndarray:
        """The stamps held on the edge, oldest first (empty for a static edge)."""
        return self._cache_of(parent, child).stamps()

    def _cache_of(self, parent: str, child: str) -> _History | _Static:
        if self._parent.get(child) != parent:
            actual = self._parent.get(child)
            detail = f"the parent of {child!r} is {actual!r}" if actual else f"{child!r} has none"
            raise FrameNotFoundError(
                f"no edge {parent}->{child} ({detail})", target=parent, source=child)
        return self._cache[child]

    def latest_common_time(self, target: str, source: str) -> float | None:
        """The stamp ``lookup(target, source)`` uses: the oldest of the newest stamps of the
        chain's non-static edges; None if all are static (or target == source)."""
        return self._walk(target, source, None)[2]

    def can_transform(self, target: str, source: str, stamp: float | None = None) -> bool:
        """Whether ``lookup(target, source, stamp)`` would succeed."""
        try:
            self._walk(target, source, stamp)
        except TransformError:
            return False
        return True

    def lookup(self, target: str, source: str, stamp: float | None = None) -> RigidTransform:
        """X_target_source at ``stamp`` (s), or at the latest common time if None.

        Raises FrameNotFoundError, ConnectivityError or ExtrapolationError (all TransformError).
        """
        source_up, target_up, t = self._walk(target, source, stamp)
        return self._climb(target_up, t).InvertAndCompose(self._climb(source_up, t))

    def transform_point(self, point: PointStamped, target_frame: str) -> PointStamped:
        """``point`` expressed in ``target_frame`` as the frames stood at the point's stamp."""
        X = self.lookup(target_frame, point.header.frame_id, point.header.stamp)
        return PointStamped(header=Header(stamp=point.header.stamp, frame_id=target_frame),
                            point=X.multiply(point.point), seq=point.seq)

    def _climb(self, children: list[str], t: float | None) -> RigidTransform:
        """X_A_C for C = children[0] and A the parent of children[-1], every edge at ``t``."""
        X = RigidTransform()
        for child in children:
            X = self._cache[child].at(t) @ X
        return X

    def _walk(self, target: str, source: str,
              stamp: float | None) -> tuple[list[str], list[str], float | None]:
        """The edges (named by child) from source and from target up to their common ancestor
        and the stamp to look up (None if all are static); raises what ``lookup`` raises."""
        if stamp is not None:
            stamp = float(stamp)
            if math.isnan(stamp):
                raise ValueError(f"stamp={stamp!r} must be a number or None")
        info = {"target": target, "source": source, "stamp": stamp}
        for name in (source, target):
            if name not in self._frames:
                known = ", ".join(sorted(self._frames)) or "none"
                raise FrameNotFoundError(f"{_request(source, target, stamp)}: frame {name!r} is "
                                         f"unknown (known frames: {known})", **info)
        parents = self._parent
        up_source = [source]
        while up_source[-1] in parents:
            up_source.append(parents[up_source[-1]])
        depth = {name: i for i, name in enumerate(up_source)}
        up_target = [target]
        while up_target[-1] not in depth:
            if up_target[-1] not in parents:
                raise ConnectivityError(
                    f"{_request(source, target, stamp)}: {source!r} is in the tree of "
                    f"{up_source[-1]!r} and {target!r} in the tree of {up_target[-1]!r}, which "
                    "are not connected", **info)
            up_target.append(parents[up_target[-1]])
        source_up, target_up = up_source[: depth[up_target[-1]]], up_target[:-1]

        latest = stamp is None
        if latest:
            t = min((self._cache[c].newest for c in source_up + target_up), default=math.inf)
            stamp = None if t == math.inf else t
        for child in source_up + target_up:
            lo, hi = self._cache[child].oldest, self._cache[child].newest
            if stamp is not None and not lo - STAMP_TOLERANCE <= stamp <= hi + STAMP_TOLERANCE:
                s_stamp, s_lo, s_hi = _format_times(stamp, lo, hi)
                raise ExtrapolationError(
                    f"cannot transform {source!r} into {target!r} at "
                    f"{'latest common t' if latest else 't'}={s_stamp} s: edge "
                    f"{parents[child]}->{child} holds [{s_lo}, {s_hi}] s (no extrapolation)",
                    edge=(parents[child], child), available=(lo, hi), target=target,
                    source=source, stamp=stamp)
        return source_up, target_up, stamp

    # ---- copying

    def __deepcopy__(self, memo: dict) -> TransformBuffer:
        # Edge values are immutable (histories) or never mutated (static poses): share them.
        new = type(self).__new__(type(self))
        new._cache_duration = self._cache_duration
        new._parent, new._cache = dict(self._parent), dict(self._cache)
        new._frames = set(self._frames)
        memo[id(self)] = new
        return new

    def __repr__(self) -> str:
        return (f"TransformBuffer({len(self._frames)} frames, {len(self._parent)} edges, "
                f"cache_duration={self._cache_duration!r})")

