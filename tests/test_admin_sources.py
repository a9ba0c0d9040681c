"""Frame sources: simulated feed, OpenCV video, recording and replay, Daheng (through a stand-in
for the vendor SDK) and GenTL; deadlines everywhere, clear errors where hardware is missing."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from administrator.config import CameraConfig
from administrator.frames import EndOfStream, Frame
from administrator.recording import RecordedFrames
from administrator.sources import (
    GXIPY_MISSING,
    DahengSource,
    FrameRecorder,
    HarvestersSource,
    SimulatedSource,
    VideoSource,
    read_image,
)
from shared.errors import DeadlineError, HardwareError, InputError
from shared.palette import PaletteConfig
from sim.camera.config import RenderConfig, SceneConfig, SensorConfig
from sim.camera.render import Renderer, RobotPose


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


def small_renderer() -> Renderer:
    cfg = RenderConfig(
        sensor=SensorConfig(width_px=160, height_px=120), scene=SceneConfig(principal_point_px=(80.0, 60.0))
    )
    return Renderer(cfg, PaletteConfig(robots=2))


def test_simulated_feed_is_deterministic_and_timed():
    def poses_at(t):
        return [RobotPose(0, 40.0 + 10 * t, 60.0, 0.0), RobotPose(1, 110.0, 60.0, 1.0)]

    a = SimulatedSource(small_renderer(), poses_at, np.random.default_rng(3), frame_rate_hz=10.0, max_frames=3)
    b = SimulatedSource(small_renderer(), poses_at, np.random.default_rng(3), frame_rate_hz=10.0, max_frames=3)
    with a, b:
        fa, fb = list(a), list(b)
    assert [f.frame_id for f in fa] == [0, 1, 2]
    assert [f.capture_time_s for f in fa] == pytest.approx([0.0, 0.1, 0.2])
    assert all(f.pixel_format == "BayerRG10" and f.image.dtype == np.uint16 for f in fa)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(fa, fb))
    with pytest.raises(EndOfStream):
        a.read()


def test_simulated_feed_paced_to_a_clock_respects_deadlines():
    clock = FakeClock()
    src = SimulatedSource(
        small_renderer(), lambda t: [], np.random.default_rng(0), frame_rate_hz=10.0, clock=clock, sleep=clock.sleep
    )
    src.read(timeout_s=1.0)  # frame 0 is due now
    with pytest.raises(DeadlineError):
        src.read(timeout_s=0.01)  # frame 1 is due in 0.1 s
    frame = src.read(timeout_s=1.0)
    assert frame.frame_id == 1 and clock.t == pytest.approx(100.1)


def test_video_file_source(tmp_path):
    import cv2

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG")
    for k in range(5):
        writer.write(np.full((48, 64, 3), 40 * k, np.uint8))
    writer.release()
    with VideoSource(path) as src:
        frames = list(src)
    assert len(frames) == 5
    assert all(f.pixel_format == "BGR8" and f.image.shape == (48, 64, 3) for f in frames)
    times = [f.capture_time_s for f in frames]
    assert times == sorted(times) and times[-1] == pytest.approx(4 / 25.0, abs=1e-3)


def test_missing_video_and_camera_are_clear_errors(tmp_path):
    with pytest.raises(HardwareError, match="no such file"):
        VideoSource(tmp_path / "nope.avi")
    with pytest.raises(HardwareError, match="camera 97"):
        VideoSource(97)


def test_record_and_replay_keep_raw_frames_and_times(tmp_path):
    rng = np.random.default_rng(0)
    frames = [Frame(rng.integers(0, 1024, (8, 12), dtype=np.uint16), 5.0 + 0.006 * k, 10 + k) for k in range(4)]
    with FrameRecorder(tmp_path / "rec") as rec:
        for f in frames:
            rec.write(f)
    replay = list(RecordedFrames(tmp_path / "rec"))
    assert [f.frame_id for f in replay] == [10, 11, 12, 13]
    assert [f.capture_time_s for f in replay] == [f.capture_time_s for f in frames]
    assert all(np.array_equal(a.image, b.image) and b.image.dtype == np.uint16 for a, b in zip(frames, replay))


def test_replay_paced_and_a_missing_file_is_an_empty_frame(tmp_path):
    frames = [Frame(np.full((8, 8), k, np.uint16), 1.0 + 0.5 * k, k) for k in range(3)]
    with FrameRecorder(tmp_path / "rec") as rec:
        for f in frames:
            rec.write(f)
    (tmp_path / "rec" / "frames" / "00000001.png").unlink()
    clock = FakeClock()
    src = RecordedFrames(tmp_path / "rec", pace=True, clock=clock, sleep=clock.sleep)
    assert src.read(1.0).frame_id == 0
    with pytest.raises(DeadlineError):
        src.read(0.1)
    missing = src.read(1.0)
    assert missing.frame_id == 1 and missing.image.size == 0  # the pipeline counts it as a drop
    assert clock.t == pytest.approx(100.5)


def test_replay_of_a_folder_that_is_not_a_recording(tmp_path):
    with pytest.raises(HardwareError, match="frames.csv"):
        RecordedFrames(tmp_path)
    (tmp_path / "frames.csv").write_text("a,b\n1,2\n", encoding="utf-8")
    with pytest.raises(InputError, match="expected columns"):
        RecordedFrames(tmp_path)


def test_read_image_formats(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "m16.png"), np.full((4, 6), 700, np.uint16))
    cv2.imwrite(str(tmp_path / "c8.png"), np.zeros((4, 6, 3), np.uint8))
    assert read_image(tmp_path / "m16.png").pixel_format == "BayerRG10"
    assert read_image(tmp_path / "c8.png").pixel_format == "BGR8"
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="not an image"):
        read_image(tmp_path / "junk.png")


# --------------------------------------------------------------------------- Daheng stand-in
class _Feature:
    def __init__(self, log, name):
        self.log, self.name = log, name

    def set(self, value):
        self.log.append((self.name, value))


class _Raw:
    def __init__(self, img, status, fid):
        self.img, self.status, self.fid = img, status, fid

    def get_status(self):
        return self.status

    def get_numpy_array(self):
        return self.img if self.status == 0 else None

    def get_frame_id(self):
        return self.fid

    def get_timestamp(self):
        return 1000 * self.fid


class _Stream:
    def __init__(self, script, clock):
        self.script, self.clock = script, clock

    def get_image(self, timeout=1000):
        item = self.script.pop(0) if self.script else None
        if item is None:  # the SDK waits its timeout and gives nothing
            self.clock.t += timeout / 1000.0
            return None
        return item


class _Device:
    def __init__(self, log, script, clock):
        self.log = log
        for name in (
            "TriggerMode",
            "PixelFormat",
            "Width",
            "Height",
            "ExposureAuto",
            "ExposureTime",
            "GainAuto",
            "Gain",
            "BalanceWhiteAuto",
            "BalanceRatioSelector",
            "BalanceRatio",
            "AcquisitionFrameRateMode",
            "AcquisitionFrameRate",
        ):
            setattr(self, name, _Feature(log, name))
        self.data_stream = [_Stream(script, clock)]

    def stream_on(self):
        self.log.append(("stream_on", None))

    def stream_off(self):
        self.log.append(("stream_off", None))

    def close_device(self):
        self.log.append(("close", None))


def fake_gxipy(script, clock, cameras=1):
    log: list = []
    gx = types.ModuleType("gxipy")

    class DeviceManager:
        def update_device_list(self):
            return cameras, [{"sn": "X"}] * cameras

        def open_device_by_index(self, i):
            log.append(("open", i))
            return _Device(log, script, clock)

        def open_device_by_sn(self, sn):
            log.append(("open_sn", sn))
            return _Device(log, script, clock)

    gx.DeviceManager = DeviceManager
    gx.GxPixelFormatEntry = types.SimpleNamespace(BAYER_RG10=0x0110000D, BAYER_RG8=0x01080009)
    gx.GxSwitchEntry = types.SimpleNamespace(OFF=0, ON=1)
    gx.GxAutoEntry = types.SimpleNamespace(OFF=0)
    gx.GxBalanceRatioSelectorEntry = types.SimpleNamespace(RED=0, GREEN=1, BLUE=2)
    return gx, log


def test_daheng_without_the_sdk_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gxipy", None)
    with pytest.raises(HardwareError) as err:
        DahengSource()
    assert "gxipy" in str(err.value) and "Galaxy SDK" in str(err.value)
    assert str(err.value) == GXIPY_MISSING


def test_daheng_applies_the_papers_settings_and_reads_frames(monkeypatch):
    clock = FakeClock()
    img = np.full((1200, 1920), 300, np.uint16)
    script = [_Raw(None, 1, 1), _Raw(img, 0, 2), None, None]
    gx, log = fake_gxipy(script, clock)
    monkeypatch.setitem(sys.modules, "gxipy", gx)
    cfg = CameraConfig(read_timeout_s=0.2, max_timeouts=2)
    with DahengSource(cfg, clock=clock) as cam:
        settings = dict((k, v) for k, v in log if k not in ("open", "stream_on"))
        assert settings["PixelFormat"] == gx.GxPixelFormatEntry.BAYER_RG10
        assert settings["ExposureTime"] == pytest.approx(25000.0)  # 25 ms, in microseconds
        assert settings["Gain"] == 5.0 and settings["AcquisitionFrameRate"] == 168.0
        assert settings["TriggerMode"] == gx.GxSwitchEntry.OFF
        frame = cam.read()
        assert cam.incomplete == 1  # the incomplete frame was skipped
        assert frame.frame_id == 2 and frame.pixel_format == "BayerRG10" and frame.image.shape == (1200, 1920)
        assert frame.meta["device_timestamp"] == 2000
        with pytest.raises(DeadlineError):
            cam.read()
        with pytest.raises(HardwareError, match="stopped delivering"):
            cam.read()
    assert ("stream_off", None) in log and ("close", None) in log


def test_daheng_with_no_camera_connected(monkeypatch):
    gx, _ = fake_gxipy([], FakeClock(), cameras=0)
    monkeypatch.setitem(sys.modules, "gxipy", gx)
    with pytest.raises(HardwareError, match="found no camera"):
        DahengSource()


def test_gentl_without_harvesters_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "harvesters", None)
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    with pytest.raises(HardwareError, match="harvesters"):
        HarvestersSource()
