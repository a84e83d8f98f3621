"""Image sources of jaxus.robot.images against real producers: files written by OpenCV, a video file
read through cv2.VideoCapture, and a pyigtl OpenIGTLink server on localhost."""

import socket
import threading
import time

import cv2
import numpy as np
import pytest

from jaxus.robot.images import (
    CaptureConfig,
    FolderSource,
    IgtlSource,
    ImageSourceError,
    VideoSource,
    open_source,
    to_gray01,
)


def _frames(n=3, h=40, w=60):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_to_gray01_matches_opencv_luma_and_crops():
    bgr = _frames(1)[0]
    gray = to_gray01(bgr, crop=(5, 10, 20, 15))
    ref = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)[10:25, 5:25] / 255.0
    np.testing.assert_allclose(gray, ref, atol=1e-6)
    assert gray.dtype == np.float32 and gray.shape == (15, 20)
    np.testing.assert_allclose(to_gray01(np.full((2, 2), 65535, np.uint16)), 1.0)
    with pytest.raises(ImageSourceError, match="exceeds the frame"):
        to_gray01(bgr, crop=(50, 0, 20, 10))


def test_folder_source_replays_in_order_and_names_a_corrupt_file(tmp_path):
    frames = _frames()
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), f)
    src = open_source(CaptureConfig(folder=str(tmp_path), loop=True))
    got = [src.read() for _ in range(4)]
    for g, f in zip(got, frames + frames[:1], strict=True):
        np.testing.assert_allclose(g, cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) / 255.0, atol=1e-6)
    assert FolderSource(tmp_path, loop=False).read() is not None
    (tmp_path / "99.png").write_bytes(b"not a png")
    src = FolderSource(tmp_path, loop=False)
    for _ in range(3):
        src.read()
    with pytest.raises(ImageSourceError, match="99.png: not a readable image"):
        src.read()
    with pytest.raises(ImageSourceError, match="no images"):
        FolderSource(_empty(tmp_path))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_video_source_reads_a_video_file(tmp_path):
    path = str(tmp_path / "scan.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for v in (40, 120, 200, 250):
        writer.write(np.full((48, 64, 3), v, np.uint8))
    writer.release()
    src = VideoSource(path, crop=(8, 8, 32, 24), flush=1)  # drops one frame before each read
    first, second = src.read(), src.read()
    assert first.shape == (24, 32)
    assert abs(first.mean() - 120 / 255) < 0.03 and abs(second.mean() - 250 / 255) < 0.03
    assert src.read() is None  # end of the file: a dropped frame, not an error
    src.close()
    with pytest.raises(ImageSourceError, match="cannot open video source"):
        VideoSource(str(tmp_path / "missing.avi"))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_igtl_source_returns_a_frame_sent_after_the_call():
    import pyigtl

    port = _free_port()
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    try:
        src = IgtlSource(f"127.0.0.1:{port}", "Probe", crop=(2, 1, 10, 6), timeout_s=3.0)
        t0 = time.monotonic()
        while not server.is_connected() and time.monotonic() - t0 < 10:
            time.sleep(0.02)
        old = np.full((1, 8, 12), 10, np.uint8)
        new = (np.arange(96).reshape(1, 8, 12) % 200).astype(np.uint8)
        server.send_message(pyigtl.ImageMessage(old, device_name="Probe"))
        time.sleep(0.5)  # the stale frame has arrived and waits in the client

        def later():
            time.sleep(0.3)
            server.send_message(pyigtl.ImageMessage(new, device_name="Probe"))

        threading.Thread(target=later).start()
        frame = src.read()
        np.testing.assert_allclose(frame, new[0, 1:7, 2:12] / 255.0, atol=1e-6)
        src.timeout_s = 0.2
        assert src.read() is None  # nothing sent: a dropped frame
        src.close()
    finally:
        server.stop()


def test_capture_config_refuses_ambiguous_or_bad_settings():
    with pytest.raises(ValueError, match="exactly one of"):
        CaptureConfig(device=0, folder="x")
    with pytest.raises(ValueError, match="host:port"):
        CaptureConfig(igtl="localhost")
    with pytest.raises(ValueError, match="unknown keys \\['fps'\\]"):
        CaptureConfig.from_dict({"device": 0, "fps": 30})
    with pytest.raises(ValueError, match="crop"):
        CaptureConfig(device=0, crop=(0, 0, 0, 10))
