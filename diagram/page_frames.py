"""The newest image of each kind the page shows (the cloud image, the left camera's), encoded
at most once per capture and format by whoever asks first: the push to the pages (JPEG) or a
script's GET (PNG for the cloud image)."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

# The pushed images are JPEG (at 1024x544 a ninth of PNG's encoding CPU, and cheaper for the
# browser to decode); GET /api/frame stays lossless PNG for scripts.
PNG = (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1], "image/png")
JPEG = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                 cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444], "image/jpeg")


class ImageSlot:
    """The newest image of one kind, encoded at most once per version and format by whoever
    asks first (the push or a script's GET); ``publish`` replaces one tuple."""

    def __init__(self, kind: str, channels: tuple[int, ...], script_format=JPEG) -> None:
        self.kind, self.channels, self.script_format = kind, channels, script_format
        self._latest: tuple | None = None     # (version, stamp, image, pose, published)
        self._encoded: dict[str, tuple] = {}  # extension -> (version, bytes, latest)
        self._lock = threading.Lock()
        self.encodings = 0  # how many times an image was encoded (tests: once per frame)

    def publish(self, image: np.ndarray, stamp: float, pose: list | None) -> None:
        array = np.asarray(image)
        if array.dtype != np.uint8:
            raise ValueError(f"{self.kind} image must have dtype uint8, got {array.dtype}")
        if not (array.ndim == 3 and array.shape[2] in self.channels or array.ndim == 2
                and 1 in self.channels) or 0 in array.shape[:2]:
            allowed = " or ".join(f"(H, W, {c})" if c != 1 else "(H, W)" for c in self.channels)
            raise ValueError(f"{self.kind} image must have shape {allowed}, got {array.shape}")
        latest = self._latest  # the same stamp is the same capture; "published": for ages
        version = 1 if latest is None else latest[0] + (stamp != latest[1])
        self._latest = (version, stamp, array.copy(), pose, time.monotonic())

    @property
    def version(self) -> int:
        return 0 if self._latest is None else self._latest[0]

    @property
    def stamp(self) -> float | None:
        return None if self._latest is None else self._latest[1]

    def encoded(self, image_format=JPEG) -> tuple | None:
        """(version, stamp, bytes, content type, pose (X_WC row-major 3x4 or None), published)
        of the newest image, None before any."""
        extension, params, content_type = image_format
        with self._lock:
            latest, done = self._latest, self._encoded.get(extension)
            if latest is not None and (done is None or done[0] < latest[0]):
                image = latest[2]
                if image.ndim == 3:
                    image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGR if image.shape[2] == 4
                                         else cv2.COLOR_RGB2BGR)
                done = self._encoded[extension] = (
                    latest[0], cv2.imencode(extension, image, params)[1].tobytes(), latest)
                self.encodings += 1
        if done is None:
            return None
        version, data, (_, stamp, _, pose, published) = done
        return version, stamp, data, content_type, pose, published
