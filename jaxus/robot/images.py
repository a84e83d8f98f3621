"""Image sources for a real robot: the ultrasound scanner's video through OpenCV, or a folder replay.

An image source has ``read() -> (H, W) float32 array in [0, 1] | None`` (``None``: no frame) and
``close()``. Frames are converted to grayscale and cropped to the configured fan region
``crop = (x, y, width, height)`` in pixels of the captured frame (what lies outside it — the
scanner's menus, depth scale, patient data — is not image content).

* :class:`VideoSource` wraps ``cv2.VideoCapture``: a capture card's device index (``0``), a video
  file, or a stream URL (e.g. ``rtsp://...``). It drops ``flush`` frames before each read, so the
  frame returned was taken after the probe settled, not buffered before the move.
* :class:`IgtlSource` receives IMAGE messages over OpenIGTLink (e.g. from a PLUS server or a
  scanner's research interface) with ``pyigtl`` (the maintained Python client; ``pip install
  jaxus[igtl]``). Before each read it drops the frame already waiting, so the frame returned was sent
  after the call.
* :class:`FolderSource` replays a folder of images in name order (dry runs, tests); a corrupt file is
  an error that names the file.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ImageSource", "CaptureConfig", "VideoSource", "IgtlSource", "FolderSource", "open_source",
           "to_gray01", "ImageSourceError"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class ImageSourceError(RuntimeError):
    """An image source could not be opened or read (the message names the device or file)."""


@runtime_checkable
class ImageSource(Protocol):
    def read(self) -> np.ndarray | None: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class CaptureConfig:
    """Where images come from (the ``[capture]`` table of a robot config file).

    Attributes:
      device: a ``cv2.VideoCapture`` source: device index (int or digit string), file or URL.
      igtl: ``"host:port"`` of an OpenIGTLink server sending IMAGE messages.
      igtl_device: the IMAGE messages' device name (PLUS: e.g. ``"Image_Reference"``).
      folder: a folder of images to replay instead (exactly one of ``device`` / ``igtl`` /
        ``folder``).
      timeout_s: seconds an OpenIGTLink read waits for a frame (then: a dropped frame).
      crop: ``(x, y, width, height)`` of the fan region in the captured frame, or ``None``.
      flush: frames discarded before each read (stale frames in the capture buffer).
      loop: a folder replay starts again at the first image after the last.
    """

    device: int | str | None = None
    igtl: str | None = None
    igtl_device: str = "Image"
    folder: str | None = None
    timeout_s: float = 2.0
    crop: tuple[int, int, int, int] | None = None
    flush: int = 2
    loop: bool = True

    def __post_init__(self):
        if sum(v is not None for v in (self.device, self.igtl, self.folder)) != 1:
            raise ValueError("capture: give exactly one of 'device' (index, file or URL), 'igtl' "
                             "(host:port) or 'folder'")
        if self.igtl is not None:
            _host_port(self.igtl)
        if not self.timeout_s > 0:
            raise ValueError(f"capture.timeout_s must be > 0 s, got {self.timeout_s!r}")
        if self.crop is not None:
            crop = tuple(int(c) for c in self.crop)
            if len(crop) != 4 or min(crop[2:]) <= 0 or min(crop[:2]) < 0:
                raise ValueError("capture.crop must be (x >= 0, y >= 0, width > 0, height > 0), "
                                 f"got {self.crop}")
            object.__setattr__(self, "crop", crop)
        if self.flush < 0:
            raise ValueError(f"capture.flush must be >= 0, got {self.flush}")

    @classmethod
    def from_dict(cls, d: dict) -> CaptureConfig:
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - allowed
        if unknown:
            raise ValueError(f"capture: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        return cls(**d)


def to_gray01(frame: np.ndarray, crop=None) -> np.ndarray:
    """A captured frame (H, W) or (H, W, 3|4) BGR(A), uint8/uint16/float -> cropped (h, w) float32 in
    [0, 1]."""
    import cv2

    a = np.asarray(frame)
    if crop is not None:
        x, y, w, h = crop
        if y + h > a.shape[0] or x + w > a.shape[1]:
            raise ImageSourceError(f"crop {crop} exceeds the frame of {a.shape[1]}x{a.shape[0]} pixels")
        a = a[y:y + h, x:x + w]
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY if a.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float32) / 65535.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


class VideoSource:
    """Frames from ``cv2.VideoCapture(device)``; see the module docstring."""

    def __init__(self, device, crop=None, flush: int = 2):
        import cv2

        src = int(device) if isinstance(device, str) and device.isdigit() else device
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            raise ImageSourceError(f"cannot open video source {device!r} (a capture-card index, "
                                   f"video file or stream URL)")
        self.device, self.crop, self.flush = device, crop, int(flush)

    def read(self) -> np.ndarray | None:
        for _ in range(self.flush):
            self._cap.grab()
        ok, frame = self._cap.read()
        return to_gray01(frame, self.crop) if ok and frame is not None else None

    def close(self) -> None:
        self._cap.release()


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = str(address).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"capture.igtl must be 'host:port' (e.g. '127.0.0.1:18944'), got {address!r}")
    return host, int(port)


class IgtlSource:
    """IMAGE messages of ``device_name`` from an OpenIGTLink server; see the module docstring."""

    def __init__(self, address: str, device_name: str = "Image", crop=None, timeout_s: float = 2.0):
        try:
            import pyigtl
        except ImportError as err:
            raise ImageSourceError("capture.igtl needs the pyigtl package: "
                                   "pip install 'jaxus[igtl]'") from err
        host, port = _host_port(address)
        self._client = pyigtl.OpenIGTLinkClient(host=host, port=port, start_now=True)
        self.address, self.device_name, self.crop, self.timeout_s = address, device_name, crop, timeout_s

    def read(self) -> np.ndarray | None:
        self._client.wait_for_message(self.device_name, timeout=0)  # a frame from before this call
        msg = self._client.wait_for_message(self.device_name, timeout=self.timeout_s)
        if msg is None:
            return None
        image = np.asarray(msg.image)
        if image.ndim >= 3 and image.shape[0] == 1:  # (k = 1, j, i[, components]): one 2-D frame
            image = image[0]
        if image.ndim == 3 and image.shape[2] in (3, 4):  # OpenIGTLink RGB(A) -> OpenCV's BGR(A)
            image = image[..., [2, 1, 0, *([3] if image.shape[2] == 4 else [])]]
        if image.ndim not in (2, 3):
            raise ImageSourceError(f"OpenIGTLink {self.address} sent a {image.shape} image; a 2-D frame "
                                   f"(1, rows, columns[, components]) is needed")
        return to_gray01(image, self.crop)

    def close(self) -> None:
        self._client.stop()


class FolderSource:
    """Images of a folder in name order, one per ``read``; see the module docstring."""

    def __init__(self, folder, crop=None, loop: bool = True):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ImageSourceError(f"{self.folder}: not a folder of images")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise ImageSourceError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.crop, self.loop, self.index = crop, loop, 0

    def read(self) -> np.ndarray | None:
        import cv2

        if self.index >= len(self.files):
            if not self.loop:
                return None
            self.index = 0
        path = self.files[self.index]
        self.index += 1
        frame = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if frame is None:
            raise ImageSourceError(f"{path}: not a readable image (corrupt or unsupported format)")
        return to_gray01(frame, self.crop)

    def close(self) -> None:
        pass


def open_source(config: CaptureConfig) -> ImageSource:
    """The image source a :class:`CaptureConfig` describes."""
    if config.folder is not None:
        return FolderSource(config.folder, config.crop, config.loop)
    if config.igtl is not None:
        return IgtlSource(config.igtl, config.igtl_device, config.crop, config.timeout_s)
    return VideoSource(config.device, config.crop, config.flush)
