"""Reading a recording back (``examples.repick``, the tests): the MCAP file's messages decoded
with the schemas it carries (protobuf FileDescriptorSets, JSON), and the stereo cloud of a stamp
rebuilt, to the bit, from its /stereo/disparity and /stereo/left messages.

Uses the ``mcap`` package's reader and ``protobuf``; no Drake system.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from diagram.config import STAMP_TOLERANCE
from diagram.systems.recorder import METADATA_NAME
from diagram.systems.stereo_triangulate import cloud_from_disparity
from diagram.types import CameraIntrinsics, Header, OrganizedCloud


@dataclass(frozen=True)
class Message:
    topic: str
    log_time: int                 # ns of simulated time
    schema: str                   # the schema's name ("foxglove.PointCloud", ...), "" for none
    value: object                 # the decoded message (a protobuf message or a JSON value)

    @property
    def t(self) -> float:
        return self.log_time * 1e-9


class Decoder:
    """Decodes each message with its channel's schema: protobuf through a descriptor pool made
    from the schema's FileDescriptorSet, JSON with json.loads."""

    def __init__(self) -> None:
        self._classes: dict[int, type] = {}

    def decode(self, schema, channel, data: bytes):
        if channel.message_encoding == "json":
            return json.loads(data)
        if channel.message_encoding != "protobuf" or schema is None:
            raise ValueError(f"{channel.topic}: cannot decode message encoding "
                             f"{channel.message_encoding!r}")
        cls = self._classes.get(schema.id)
        if cls is None:
            cls = self._classes[schema.id] = _protobuf_class(schema.name, schema.data)
        return cls.FromString(data)


def _protobuf_class(name: str, data: bytes) -> type:
    files = {f.name: f for f in descriptor_pb2.FileDescriptorSet.FromString(data).file}
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()

    def add(fname: str) -> None:          # dependencies first
        if fname in added:
            return
        for dep in files[fname].dependency:
            add(dep)
        pool.Add(files[fname])
        added.add(fname)

    for fname in files:
        add(fname)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


class Recording:
    """An MCAP file written by FoxgloveRecorder."""

    def __init__(self, path) -> None:
        self.path = str(path)
        self._decoder = Decoder()

    def messages(self, topics=None) -> Iterator[Message]:
        """Every message (of ``topics``), in log-time order, decoded."""
        with open(self.path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, m in reader.iter_messages(topics=topics, log_time_order=True):
                yield Message(channel.topic, m.log_time, schema.name if schema else "",
                              self._decoder.decode(schema, channel, m.data))

    def channels(self) -> dict:
        """topic -> (message encoding, schema name, schema encoding, metadata)."""
        with open(self.path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is None:
            raise ValueError(f"{self.path}: no summary (the file was not finalized)")
        out = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            out[channel.topic] = (channel.message_encoding, schema.name if schema else "",
                                  schema.encoding if schema else "", dict(channel.metadata))
        return out

    def run_config(self) -> dict | None:
        """The run's Config.to_dict(), from the file's metadata record."""
        with open(self.path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == METADATA_NAME:
                    return json.loads(record.metadata["config"])
        return None

    def stamps(self) -> list[float]:
        """The capture stamps of the recorded clouds (s)."""
        return [_stamp(m.value.timestamp) for m in self.messages(["/stereo/disparity"])]

    def cloud(self, stamp: float) -> OrganizedCloud:
        """The stereo cloud captured at ``stamp`` (within STAMP_TOLERANCE), triangulated again
        from its disparity map with the stereo system's own function, the colours from the left
        image; ValueError naming the stamps recorded if there is none."""
        disparity, left, meta = None, None, None
        for m in self.messages(["/stereo/disparity", "/stereo/left"]):
            if abs(_stamp(m.value.timestamp) - stamp) > STAMP_TOLERANCE:
                continue
            if m.topic == "/stereo/disparity":
                disparity = m.value
            else:
                left = m.value
        if disparity is None:
            stamps = self.stamps()
            held = (f"{len(stamps)} clouds from {stamps[0]:.4f} to {stamps[-1]:.4f} s"
                    if stamps else "no clouds (was recording.disparity off?)")
            raise ValueError(f"{self.path}: no cloud stamped {stamp:.4f} s (within "
                             f"{STAMP_TOLERANCE * 1000:g} ms); it holds {held}")
        meta = self.channels()["/stereo/disparity"][3]
        d = np.frombuffer(disparity.data, "<f4").reshape(disparity.height, disparity.width)
        d = d.astype(np.float32)             # a writable, native copy
        d.flags.writeable = False
        if left is not None:
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(left.data, np.uint8),
                                            cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        else:
            rgb = np.zeros((*d.shape, 3), np.uint8)
        k = CameraIntrinsics(disparity.width, disparity.height, float(meta["fx"]),
                             float(meta["fy"]), float(meta["cx"]), float(meta["cy"]))
        header = Header(_stamp(disparity.timestamp), disparity.frame_id)
        return cloud_from_disparity(header, d, rgb, k, float(meta["baseline"]),
                                    float(meta["disparity_sigma"]))


def _stamp(ts) -> float:
    """A Foxglove Timestamp as seconds."""
    return ts.seconds + ts.nanos * 1e-9
