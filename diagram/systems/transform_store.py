"""Stamped frame transforms: a time-travel TransformBuffer and the system that fills it.

``TransformBuffer`` is a tf-style frame tree whose edges keep a short history of poses, so a
point captured at time t can be moved into another frame as the robot stood at t.
``StampedTransformStore`` samples named MultibodyPlant frames every period into one such buffer,
held in the store's abstract state and published on its ``transforms`` port.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping
from typing import NamedTuple

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.value import Value
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, FrameIndex
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    InputPort,
    LeafSystem,
    OutputPort,
    State,
    ValueProducer,
)

from diagram.types import Header, PointStamped

__all__ = [
    "ConnectivityError",
    "ExtrapolationError",
    "FrameNotFoundError",
    "StampedTransformStore",
    "TransformBuffer",
    "TransformError",
]

_Quat = tuple[float, float, float, float]  # w, x, y, z; unit length
_Vec = tuple[float, float, float]
_Pose = tuple[_Quat, _Vec]  # X_AB as (rotation of B in A, p_AB_A)

_IDENTITY: _Pose = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


# --------------------------------------------------------------------------------------------
# Errors


class TransformError(LookupError):
    """A lookup that cannot be answered; carries the frames and the stamp asked for."""

    def __init__(
        self,
        message: str,
        *,
        target: str | None = None,
        source: str | None = None,
        stamp: float | None = None,
    ) -> None:
        super().__init__(message)
        self.target = target
        self.source = source
        self.stamp = stamp


class ExtrapolationError(TransformError):
    """The stamp lies outside the interval held by an edge of the chain (too old or too new).

    ``edge`` is (parent, child) of the first edge that does not cover the stamp and
    ``available`` the [oldest, newest] stamps it holds.
    """

    def __init__(
        self,
        message: str,
        *,
        edge: tuple[str, str] | None = None,
        available: tuple[float, float] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(message, **kwargs)
        self.edge = edge
        self.available = available


class FrameNotFoundError(TransformError):
    """A frame named in the request is not in the buffer."""


class ConnectivityError(TransformError):
    """The two frames are in different trees (no common ancestor)."""


def _format_times(*values: float) -> list[str]:
    """Seconds with 3 decimals, or more if 3 would print distinct values alike."""
    distinct = len(set(values))
    for decimals in (3, 6, 9):
        texts = [f"{v:.{decimals}f}" for v in values]
        if len(set(texts)) == distinct:
            break
    return texts


def _request(source: str, target: str, stamp: float | None) -> str:
    when = "the latest common time" if stamp is None else f"t={_format_times(stamp)[0]} s"
    return f"cannot transform {source!r} into {target!r} at {when}"


# --------------------------------------------------------------------------------------------
# Quaternion / pose arithmetic on plain floats (faster than numpy for 4-vectors)


def _qmul(a: _Quat, b: _Quat) -> _Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qrotate(q: _Quat, v: _Vec) -> _Vec:
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def _compose(X_AB: _Pose, X_BC: _Pose) -> _Pose:
    (q_AB, p_AB), (q_BC, p_BC) = X_AB, X_BC
    r = _qrotate(q_AB, p_BC)
    return _qmul(q_AB, q_BC), (p_AB[0] + r[0], p_AB[1] + r[1], p_AB[2] + r[2])


def _invert(X_AB: _Pose) -> _Pose:
    (w, x, y, z), p = X_AB
    q_BA = (w, -x, -y, -z)
    r = _qrotate(q_BA, p)
    return q_BA, (-r[0], -r[1], -r[2])


def _normalized(q: Iterable[float]) -> _Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def _slerp(q0: _Quat, q1: _Quat, s: float) -> _Quat:
    """Spherical interpolation from q0 (s=0) to q1 (s=1) along the shortest arc."""
    a0, a1, a2, a3 = q0
    b0, b1, b2, b3 = q1
    if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:
        b0, b1, b2, b3 = -b0, -b1, -b2, -b3
    # Angle between the 4-vectors; atan2 keeps it accurate near 0 where acos(dot) is not.
    theta = 2.0 * math.atan2(
        math.hypot(b0 - a0, b1 - a1, b2 - a2, b3 - a3),
        math.hypot(b0 + a0, b1 + a1, b2 + a2, b3 + a3),
    )
    if theta < 1e-6:
        w0, w1 = 1.0 - s, s  # the sine ratios equal these to O(theta^2)
    else:
        sin_theta = math.sin(theta)
        w0 = math.sin((1.0 - s) * theta) / sin_theta
        w1 = math.sin(s * theta) / sin_theta
    r0, r1, r2, r3 = w0 * a0 + w1 * b0, w0 * a1 + w1 * b1, w0 * a2 + w1 * b2, w0 * a3 + w1 * b3
    n = math.hypot(r0, r1, r2, r3)
    return (r0 / n, r1 / n, r2 / n, r3 / n)


def _pose_from_rigid(X: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(X, RigidTransform):
        raise TypeError(f"expected a pydrake.math.RigidTransform, got {type(X).__name__}")
    return X.rotation().ToQuaternion().wxyz(), X.translation()


def _rigid_from_pose(X: _Pose) -> RigidTransform:
    q, p = X
    return RigidTransform(Quaternion(*_normalized(q)), np.array(p))


# --------------------------------------------------------------------------------------------
# Per-edge time caches (they know nothing of frame names)


# Samples within this much of the cutoff are kept, so that periodic stamps (k * period, with
# rounding) keep a full cache_duration rather than one period less.
_PRUNE_SLACK = 1e-9


class _TimeCache:
    """One edge's pose history, oldest first, in fixed-size numpy chunks.

    Each chunk holds CHUNK times (N,), unit quaternions wxyz (N, 4) and translations (N, 3).
    Inserting appends to the last chunk and drops samples older than ``newest - max_age``
    (with 1 ns slack), whole chunks at a time once they are empty. A copy shares the chunks:
    full ones are never written again, and the last one is copied on the first write after a
    copy (copy-on-write), so copying an edge costs a list copy, not its whole history; Drake
    copies abstract state twice per unrestricted update, so this is the store's main cost.
    """

    CHUNK = 32
    __slots__ = ("_max_age", "_t", "_q", "_p", "_firsts", "_start", "_n", "_tail_n",
                 "_tail_shared", "newest", "oldest")
    is_static = False

    def __init__(self, max_age: float) -> None:
        self._max_age = max_age
        self._t: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._firsts: list[float] = []   # stamp of each chunk's slot 0
        self._start = 0                  # first valid slot in chunk 0
        self._n = 0
        self._tail_n = 0                 # filled slots of the last chunk
        self._tail_shared = False
        self.oldest = math.inf
        self.newest = -math.inf

    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return len(self._t) * self.CHUNK

    def covers(self, stamp: float) -> bool:
        return self.oldest <= stamp <= self.newest

    def _at(self, k: int) -> tuple[int, int]:
        """Chunk and slot of the k-th held sample (0 = oldest)."""
        return divmod(self._start + k, self.CHUNK)

    def _count_before(self, stamp: float) -> int:
        """How many held samples are strictly older than ``stamp``."""
        c = max(bisect.bisect_left(self._firsts, stamp) - 1, 0)
        lo = self._start if c == 0 else 0
        hi = self._tail_n if c == len(self._t) - 1 else self.CHUNK
        i = lo + int(self._t[c][lo:hi].searchsorted(stamp))
        if i == hi and c + 1 < len(self._t):     # all of chunk c is older: next chunk's 0
            c, i = c + 1, 0
        return c * self.CHUNK + i - self._start

    def _own_tail(self) -> None:
        if self._tail_shared:
            self._t[-1] = self._t[-1].copy()
            self._q[-1] = self._q[-1].copy()
            self._p[-1] = self._p[-1].copy()
            self._tail_shared = False

    def insert(self, stamp: float, q: Iterable[float], p: Iterable[float]) -> None:
        """Append a sample; an equal stamp replaces the newest, an older one is refused."""
        if self._n:
            if stamp < self.newest:
                raise ValueError(f"stamp {stamp!r} is older than the newest held ({self.newest!r})")
            if stamp == self.newest:
                c, i = self._at(self._n - 1)
                if c == len(self._t) - 1:
                    self._own_tail()
                else:  # the newest sits at the end of a full (shared) chunk: copy that one
                    self._t[c], self._q[c], self._p[c] = (
                        self._t[c].copy(), self._q[c].copy(), self._p[c].copy())
                self._q[c][i] = q
                self._p[c][i] = p
                return
        if not self._t or self._tail_n == self.CHUNK:
            self._t.append(np.empty(self.CHUNK))
            self._q.append(np.empty((self.CHUNK, 4)))
            self._p.append(np.empty((self.CHUNK, 3)))
            self._firsts.append(stamp)
            self._tail_n = 0
            self._tail_shared = False
        else:
            self._own_tail()
        i = self._tail_n
        self._t[-1][i] = stamp
        self._q[-1][i] = q
        self._p[-1][i] = p
        self._tail_n += 1
        self._n += 1
        self.newest = stamp
        if self._n == 1:
            self.oldest = stamp
        cutoff = stamp - self._max_age - _PRUNE_SLACK
        if self.oldest < cutoff:
            drop = min(self._count_before(cutoff), self._n - 1)  # the new sample stays
            self._start += drop
            self._n -= drop
            whole = self._start // self.CHUNK
            if whole:
                del self._t[:whole], self._q[:whole], self._p[:whole], self._firsts[:whole]
                self._start -= whole * self.CHUNK
            self.oldest = float(self._t[0][self._start])

    def _sample(self, k: int) -> tuple[float, list, list]:
        c, i = self._at(k)
        return float(self._t[c][i]), self._q[c][i].tolist(), self._p[c][i].tolist()

    def value_at(self, stamp: float) -> _Pose:
        """The pose at ``stamp``, which must lie in [oldest, newest]: a held sample exactly, or
        linear interpolation of translation and slerp of rotation between its two neighbours."""
        j = min(self._count_before(stamp), self._n - 1)
        t1, q1, p1 = self._sample(j)
        if t1 == stamp or j == 0:
            return tuple(q1), tuple(p1)
        t0, q0, p0 = self._sample(j - 1)
        s = (stamp - t0) / (t1 - t0)
        return _slerp(q0, q1, s), (
            p0[0] + s * (p1[0] - p0[0]),
            p0[1] + s * (p1[1] - p0[1]),
            p0[2] + s * (p1[2] - p0[2]),
        )

    def stamps(self) -> np.ndarray:
        """The held stamps, oldest first (a copy)."""
        if not self._n:
            return np.empty(0)
        flat = np.concatenate(self._t)
        return flat[self._start:self._start + self._n].copy()

    def __deepcopy__(self, memo: dict) -> _TimeCache:
        new = _TimeCache.__new__(_TimeCache)
        new._max_age = self._max_age
        new._t, new._q, new._p = list(self._t), list(self._q), list(self._p)
        new._firsts = list(self._firsts)
        new._start, new._n, new._tail_n = self._start, self._n, self._tail_n
        new.oldest, new.newest = self.oldest, self.newest
        # Both now share the last chunk: whichever writes first copies it.
        new._tail_shared = self._tail_shared = bool(self._t)
        return new


class _StaticCache:
    """The same interface as _TimeCache holding one pose valid at all times."""

    __slots__ = ("_pose",)
    is_static = True
    oldest = -math.inf
    newest = math.inf

    def __init__(self) -> None:
        self._pose = _IDENTITY

    def __len__(self) -> int:
        return 1

    def covers(self, stamp: float) -> bool:
        return True

    def insert(self, stamp: float | None, q: Iterable[float], p: Iterable[float]) -> None:
        self._pose = (_normalized(q), tuple(float(c) for c in p))

    def value_at(self, stamp: float | None) -> _Pose:
        return self._pose

    def stamps(self) -> np.ndarray:
        return np.empty(0)

    def __deepcopy__(self, memo: dict) -> _StaticCache:
        new = _StaticCache.__new__(_StaticCache)
        new._pose = self._pose  # immutable tuples
        return new


_Cache = _TimeCache | _StaticCache


# --------------------------------------------------------------------------------------------
# The frame graph


class _Chain(NamedTuple):
    """Edges (named by child) from source up to the common ancestor and from target up to it."""

    source_up: list[str]
    target_up: list[str]
    stamp: float | None  # None when every edge is static


class TransformBuffer:
    """A tree of frames (each child has one parent) with a time cache of X_parent_child per edge.

    ``lookup(target, source, stamp)`` returns X_target_source, chaining through the nearest
    common ancestor and interpolating each edge at ``stamp`` (never extrapolating); ``stamp=None``
    means the latest time every non-static edge of the chain knows. Samples older than
    ``newest - cache_duration`` on an edge are dropped; each edge's storage grows and shrinks
    in chunks with what ``cache_duration`` needs.

    Copying is cheap (copy-on-write chunks), as a Drake abstract state needs.
    """

    def __init__(self, cache_duration: float = 10.0) -> None:
        if not cache_duration > 0.0:
            raise ValueError(f"cache_duration={cache_duration!r} must be > 0 s")
        self._cache_duration = float(cache_duration)
        self._parent: dict[str, str] = {}  # child -> parent
        self._cache: dict[str, _Cache] = {}  # child -> history of X_parent_child
        self._frames: set[str] = set()

    @property
    def cache_duration(self) -> float:
        return self._cache_duration

    # ---- writing

    def set_transform(
        self, parent: str, child: str, stamp: float, X_parent_child: RigidTransform
    ) -> None:
        """Record X_parent_child at ``stamp`` (s); stamps per edge must be non-decreasing."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp={stamp!r} must be finite")
        q, p = _pose_from_rigid(X_parent_child)
        self._insert(parent, child, stamp, q, p)

    def set_static_transform(self, parent: str, child: str, X_parent_child: RigidTransform) -> None:
        """Record X_parent_child valid at all times (replaces an earlier static value)."""
        q, p = _pose_from_rigid(X_parent_child)
        self._edge(parent, child, static=True).insert(None, q, p)

    def _insert(self, parent: str, child: str, stamp: float, q, p) -> None:
        cache = self._edge(parent, child, static=False)
        if stamp < cache.newest:
            raise ValueError(
                f"stamp={stamp!r} s on edge {parent}->{child} is older than the newest held "
                f"({cache.newest!r} s); stamps on an edge must be non-decreasing"
            )
        cache.insert(stamp, q, p)

    def _edge(self, parent: str, child: str, *, static: bool) -> _Cache:
        cache = self._cache.get(child)
        if cache is not None:
            if self._parent[child] != parent:
                raise ValueError(
                    f"frame {child!r} already has parent {self._parent[child]!r}; cannot give it "
                    f"parent {parent!r} (each frame has exactly one parent)"
                )
            if cache.is_static != static:
                kinds = ("time-stamped", "static")
                raise ValueError(
                    f"edge {parent}->{child} is {kinds[cache.is_static]}; it cannot be given a "
                    f"{kinds[static]} value"
                )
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
                raise ValueError(
                    f"edge {parent}->{child} would close a loop: {child!r} is an ancestor of "
                    f"{parent!r}"
                )
        cache = _StaticCache() if static else _TimeCache(self._cache_duration)
        self._parent[child] = parent
        self._cache[child] = cache
        self._frames.add(parent)
        self._frames.add(child)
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
        return self._cache_of(parent, child).is_static

    def time_range(self, parent: str, child: str) -> tuple[float, float]:
        """(oldest, newest) stamp held on the edge; (-inf, inf) for a static edge."""
        cache = self._cache_of(parent, child)
        return cache.oldest, cache.newest

    def stamps(self, parent: str, child: str) -> np.ndarray:
        """The stamps held on the edge, oldest first (empty for a static edge)."""
        return self._cache_of(parent, child).stamps()

    def _cache_of(self, parent: str, child: str) -> _Cache:
        if self._parent.get(child) != parent:
            actual = self._parent.get(child)
            detail = f"the parent of {child!r} is {actual!r}" if actual else f"{child!r} has none"
            raise FrameNotFoundError(
                f"no edge {parent}->{child} ({detail})", target=parent, source=child
            )
        return self._cache[child]

    def latest_common_time(self, target: str, source: str) -> float | None:
        """The stamp ``lookup(target, source)`` uses: the oldest of the newest stamps of the
        chain's non-static edges; None if all are static (or target == source)."""
        chain, error = self._walk(target, source, None)
        if error is not None:
            raise error
        return chain.stamp

    def can_transform(self, target: str, source: str, stamp: float | None = None) -> bool:
        """Whether ``lookup(target, source, stamp)`` would succeed."""
        return self._walk(target, source, stamp)[1] is None

    def lookup(self, target: str, source: str, stamp: float | None = None) -> RigidTransform:
        """X_target_source at ``stamp`` (s), or at the latest common time if None.

        Raises FrameNotFoundError, ConnectivityError or ExtrapolationError (all TransformError).
        """
        return _rigid_from_pose(self._lookup_pose(target, source, stamp))

    def transform_point(self, point: PointStamped, target_frame: str) -> PointStamped:
        """``point`` expressed in ``target_frame`` as the frames stood at the point's stamp."""
        q, p = self._lookup_pose(target_frame, point.header.frame_id, point.header.stamp)
        r = _qrotate(q, tuple(point.point.tolist()))
        return PointStamped(
            header=Header(stamp=point.header.stamp, frame_id=target_frame),
            point=np.array([r[0] + p[0], r[1] + p[1], r[2] + p[2]]),
            seq=point.seq,
        )

    def _lookup_pose(self, target: str, source: str, stamp: float | None) -> _Pose:
        chain, error = self._walk(target, source, stamp)
        if error is not None:
            raise error
        t = chain.stamp
        X_A_source = None  # A climbs from source to the common ancestor
        for child in chain.source_up:
            X = self._cache[child].value_at(t)
            X_A_source = X if X_A_source is None else _compose(X, X_A_source)
        X_A_target = None
        for child in chain.target_up:
            X = self._cache[child].value_at(t)
            X_A_target = X if X_A_target is None else _compose(X, X_A_target)
        if X_A_target is None:
            return X_A_source or _IDENTITY
        X_target_A = _invert(X_A_target)
        return X_target_A if X_A_source is None else _compose(X_target_A, X_A_source)

    def _walk(
        self, target: str, source: str, stamp: float | None
    ) -> tuple[_Chain | None, TransformError | None]:
        """The one tree walk behind lookup and can_transform: the chain, or the error to raise."""
        if stamp is not None:
            stamp = float(stamp)
            if math.isnan(stamp):
                raise ValueError(f"stamp={stamp!r} must be a number or None")
        info = {"target": target, "source": source, "stamp": stamp}
        for name in (source, target):
            if name not in self._frames:
                known = ", ".join(sorted(self._frames)) or "none"
                return None, FrameNotFoundError(
                    f"{_request(source, target, stamp)}: frame {name!r} is unknown "
                    f"(known frames: {known})",
                    **info,
                )
        parents = self._parent
        up_source = [source]
        while up_source[-1] in parents:
            up_source.append(parents[up_source[-1]])
        depth = {name: i for i, name in enumerate(up_source)}
        up_target = [target]
        while up_target[-1] not in depth:
            if up_target[-1] not in parents:
                return None, ConnectivityError(
                    f"{_request(source, target, stamp)}: {source!r} is in the tree of "
                    f"{up_source[-1]!r} and {target!r} in the tree of {up_target[-1]!r}, which "
                    "are not connected",
                    **info,
                )
            up_target.append(parents[up_target[-1]])
        source_up = up_source[: depth[up_target[-1]]]
        target_up = up_target[:-1]

        latest = stamp is None
        if latest:
            t = min((self._cache[c].newest for c in source_up + target_up), default=math.inf)
            stamp = None if t == math.inf else t
        if stamp is not None:
            for child in source_up + target_up:
                cache = self._cache[child]
                if not cache.covers(stamp):
                    lo, hi = cache.oldest, cache.newest
                    s_stamp, s_lo, s_hi = _format_times(stamp, lo, hi)
                    when = "latest common t" if latest else "t"
                    return None, ExtrapolationError(
                        f"cannot transform {source!r} into {target!r} at {when}={s_stamp} s: "
                        f"edge {parents[child]}->{child} holds [{s_lo}, {s_hi}] s "
                        "(no extrapolation)",
                        edge=(parents[child], child),
                        available=(lo, hi),
                        target=target,
                        source=source,
                        stamp=stamp,
                    )
        return _Chain(source_up, target_up, stamp), None

    # ---- copying

    def __deepcopy__(self, memo: dict) -> TransformBuffer:
        new = type(self).__new__(type(self))
        new._cache_duration = self._cache_duration
        new._parent = dict(self._parent)  # str -> str, immutable values
        new._cache = {child: cache.__deepcopy__(memo) for child, cache in self._cache.items()}
        new._frames = set(self._frames)
        memo[id(self)] = new
        return new

    def __repr__(self) -> str:
        return (
            f"TransformBuffer({len(self._frames)} frames, {len(self._parent)} edges, "
            f"cache_duration={self._cache_duration!r})"
        )


# --------------------------------------------------------------------------------------------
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
                f"plant frame name {name!r} (for {published!r}) is ambiguous: {e}"
            ) from e
    known = sorted({plant.get_frame(FrameIndex(i)).name() for i in range(plant.num_frames())})
    raise ValueError(
        f"plant has no frame named {name!r} (for published frame {published!r}); known frames: "
        + ", ".join(known)
    )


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
    ``"world"`` is ``plant.world_frame()``. An initialization event records the t=0 sample and a
    periodic unrestricted update appends one sample per edge every ``period`` s; each edge keeps
    ``cache_duration`` s. Edges whose child is named in ``static`` are recorded once (at the first
    update) as static transforms.

    ``transforms`` is the TransformBuffer held in the abstract state. Treat it as read-only: it is
    never modified after it has been handed out (each update writes into a fresh copy), so a
    consumer may keep it, but must not mutate it.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        tree: Mapping[str, tuple[str, str]],
        period: float = 0.01,
        cache_duration: float = 10.0,
        static: Iterable[str] = (),
    ) -> None:
        super().__init__()
        if not plant.is_finalized():
            raise ValueError("plant must be finalized before building a StampedTransformStore")
        if not (period > 0.0 and math.isfinite(period)):
            raise ValueError(f"period={period!r} must be a positive number of seconds")
        if not cache_duration > 0.0:
            raise ValueError(f"cache_duration={cache_duration!r} must be > 0 s")
        if isinstance(static, str):
            static = (static,)
        self._plant = plant
        self._edges = self._make_edges(plant, dict(tree), frozenset(static))

        self._robot_state_port = self.DeclareVectorInputPort(
            "robot_state", plant.num_multibody_states()
        )
        # Scratch plant Context lives in a cache entry, so nothing mutable sits in members.
        self._plant_context = self.DeclareCacheEntry(
            description="plant context at robot_state",
            value_producer=ValueProducer(
                allocate=lambda: Value[object](plant.CreateDefaultContext()),
                calc=self._calc_plant_context,
            ),
            prerequisites_of_calc={self.input_port_ticket(self._robot_state_port.get_index())},
        )
        self._buffer_index = self.DeclareAbstractState(
            Value[object](TransformBuffer(cache_duration))
        )
        self._transforms_port = self.DeclareAbstractOutputPort(
            "transforms",
            alloc=lambda: Value[object](None),
            calc=self._calc_transforms,
            prerequisites_of_calc={self.abstract_state_ticket(self._buffer_index)},
        )
        self.DeclareInitializationUnrestrictedUpdateEvent(self._record)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._record)

    @staticmethod
    def _make_edges(
        plant: MultibodyPlant, tree: dict[str, tuple[str, str]], static: frozenset[str]
    ) -> tuple[_Edge, ...]:
        if not tree:
            raise ValueError("tree must name at least one frame")
        if "world" in tree:
            raise ValueError("'world' is the root (plant.world_frame()); it cannot be a tree key")
        unknown_static = sorted(static - tree.keys())
        if unknown_static:
            raise ValueError(f"static={unknown_static} are not frames of tree {sorted(tree)}")
        for child, value in tree.items():
            if not (isinstance(value, tuple | list) and len(value) == 2):
                raise ValueError(
                    f"tree[{child!r}]={value!r} must be (parent published name, plant frame name)"
                )
            if value[0] != "world" and value[0] not in tree:
                raise ValueError(
                    f"parent {value[0]!r} of {child!r} must be 'world' or one of {sorted(tree)}"
                )
        for child in tree:  # every chain must end at world
            f, steps = child, 0
            while f != "world":
                f, steps = tree[f][0], steps + 1
                if steps > len(tree):
                    raise ValueError(f"tree has a loop through {child!r}; chains must end at world")
        frames = {"world": plant.world_frame()}
        frames.update({c: _plant_frame(plant, name, c) for c, (_, name) in tree.items()})
        return tuple(
            _Edge(parent, child, frames[parent], frames[child], child in static)
            for child, (parent, _) in tree.items()
        )

    def robot_state_input_port(self) -> InputPort:
        return self._robot_state_port

    def transforms_output_port(self) -> OutputPort:
        return self._transforms_port

    def _calc_plant_context(self, context: Context, value: Value) -> None:
        plant_context = value.get_mutable_value()
        self._plant.SetPositionsAndVelocities(plant_context, self._robot_state_port.Eval(context))

    def _record(self, context: Context, state: State) -> None:
        plant_context = self._plant_context.Eval(context)
        value = state.get_mutable_abstract_state(self._buffer_index)
        buffer = value.get_mutable_value()
        if buffer is context.get_abstract_state(self._buffer_index).get_value():
            # Drake's Value[object] deep-copies on SetFrom, so the State it hands an unrestricted
            # update never shares the Context's buffer; copy here should that ever change.
            buffer = buffer.__deepcopy__({})
            value.set_value(buffer)
        t = context.get_time()
        for edge in self._edges:
            if edge.static and buffer.has_frame(edge.child) and buffer.parent(edge.child):
                continue
            X = self._plant.CalcRelativeTransform(plant_context, edge.frame_P, edge.frame_C)
            if edge.static:
                buffer.set_static_transform(edge.parent, edge.child, X)
            else:
                buffer.set_transform(edge.parent, edge.child, t, X)

    def _calc_transforms(self, context: Context, output: Value) -> None:
        # The output hands out the state's own object, without a copy. That is safe because the
        # state object is never mutated in place after this: every unrestricted update works on
        # a State that the framework filled by Value[object].SetFrom (a deepcopy), and applying
        # it replaces the Context's object by another deepcopy. A buffer handed out here is thus
        # frozen from then on; consumers must treat it as read-only.
        output.set_value(context.get_abstract_state(self._buffer_index).get_value())

    @staticmethod
    def AddToBuilder(
        builder: DiagramBuilder,
        *,
        plant: MultibodyPlant,
        tree: Mapping[str, tuple[str, str]],
        period: float = 0.01,
        cache_duration: float = 10.0,
        static: Iterable[str] = (),
        name: str = "transforms",
    ) -> StampedTransformStore:
        """Adds a store named ``name``, connects the plant's state output to it, returns it."""
        store = builder.AddSystem(
            StampedTransformStore(
                plant=plant, tree=tree, period=period, cache_duration=cache_duration, static=static
            )
        )
        store.set_name(name)
        builder.Connect(plant.get_state_output_port(), store.robot_state_input_port())
        return store
