"""Frame sources: the simulated feed, OpenCV (video file or camera), and industrial cameras
(Daheng through gxipy, any GenTL camera through harvesters); a replayed recording is
:class:`administrator.recording.RecordedFrames`.

All follow :class:`~administrator.frames.FrameSource`: ``read(timeout_s)`` gives a
:class:`~administrator.frames.Frame` or raises ``DeadlineError`` (nothing in time),
``EndOfStream`` (a finite source is done) or ``HardwareError`` (a device is missing, refused,
or has stopped: after ``max_timeouts`` consecutive timeouts a live source gives up). Vendor
SDKs and OpenCV are imported when a source opens, never at import time.
"""

from __future__ import annotations

import csv
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from administrator.config import CameraConfig
from administrator.frames import EndOfStream, Frame, FrameSource
from administrator.recording import INDEX_NAME, PNG_FIELDS
from shared.errors import DeadlineError, HardwareError, InputError

Clock = Callable[[], float]


class _TimeoutCounter:
    """Consecutive read timeouts of a live source; too many and the camera counts as stopped."""

    def __init__(self, what: str, limit: int) -> None:
        self.what, self.limit, self.count = what, limit, 0

    def timeout(self, waited_s: float) -> None:
        self.count += 1
        if self.count >= self.limit:
            raise HardwareError(
                f"{self.what} stopped delivering frames: {self.count} reads in a row timed out ({waited_s:.3g} s each)"
            )
        raise DeadlineError(f"{self.what}: no frame within {waited_s:.3g} s")

    def ok(self) -> None:
        self.count = 0


# --------------------------------------------------------------------------- simulated feed
class SimulatedSource(FrameSource):
    """Frames rendered by :class:`sim.camera.render.Renderer` from a world's poses.

    ``poses_at(t_s)`` gives the robots' poses (``RobotPose``) at simulated time ``t_s``; frame
    ``k`` is taken at ``t0_s + k / frame_rate_hz`` (lockstep: as fast as rendering allows, the
    simulated clock is the capture time). With ``clock`` and ``sleep`` given, frames are paced
    to that clock instead (real time), and a read that would wait past its deadline raises
    ``DeadlineError``. Noise comes from ``rng``: the same seed gives the same frames.
    """

    name = "simulated"

    def __init__(
        self,
        renderer,
        poses_at: Callable[[float], Sequence],
        rng: np.random.Generator,
        frame_rate_hz: float = 168.0,
        t0_s: float = 0.0,
        max_frames: int | None = None,
        clock: Clock | None = None,
        sleep: Callable[[float], None] | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng: expected a numpy.random.Generator")
        if not frame_rate_hz > 0:
            raise InputError(f"frame_rate_hz = {frame_rate_hz!r}: must be > 0")
        self.renderer = renderer
        self.poses_at = poses_at
        self.rng = rng
        self.period_s = 1.0 / frame_rate_hz
        self.t0_s = t0_s
        self.max_frames = max_frames
        self.clock, self.sleep = clock, sleep
        self.next_id = 0
        self._start_wall = None if clock is None else clock()
        self.closed = False

    def read(self, timeout_s: float | None = None) -> Frame:
        if self.closed:
            raise EndOfStream("simulated feed: closed")
        if self.max_frames is not None and self.next_id >= self.max_frames:
            raise EndOfStream(f"simulated feed: {self.max_frames} frames done")
        t = self.t0_s + self.next_id * self.period_s
        if self.clock is not None:
            wait = (self._start_wall + (t - self.t0_s)) - self.clock()
            if timeout_s is not None and wait > timeout_s:
                if self.sleep is not None:
                    self.sleep(timeout_s)
                raise DeadlineError(f"simulated feed: next frame due in {wait:.3g} s, past the deadline")
            if wait > 0 and self.sleep is not None:
                self.sleep(wait)
        raw = self.renderer.render_raw(self.poses_at(t), self.rng)
        fmt = {8: "BayerRG8", 10: "BayerRG10"}.get(self.renderer.cfg.sensor.bit_depth)
        if fmt is None:
            raise InputError("simulated feed: only 8- and 10-bit sensors map to a frame format")
        if fmt == "BayerRG8":
            raw = raw.astype(np.uint8)
        frame = Frame(raw, t, self.next_id, fmt, {"source": self.name})
        self.next_id += 1
        return frame

    def close(self) -> None:
        self.closed = True


# --------------------------------------------------------------------------- OpenCV
class VideoSource(FrameSource):
    """A video file (read in order, timestamps from the container) or a camera index (a
    background grabber keeps only the newest frame, so a slow consumer never lags).

    Frames are ``BGR8``. ``clock``: time base of a live camera's capture times (monotonic).
    """

    name = "video"

    def __init__(
        self, target: str | int | Path, timeout_s: float = 0.5, max_timeouts: int = 10, clock: Clock = time.monotonic
    ) -> None:
        import cv2

        self.cv2 = cv2
        self.live = isinstance(target, int)
        self.target = target
        self.timeout_s = timeout_s
        self.clock = clock
        if not self.live:
            path = Path(target)
            if not path.is_file():
                raise HardwareError(f"video {path}: no such file")
            self.cap = cv2.VideoCapture(str(path))
        else:
            self.cap = cv2.VideoCapture(int(target))
        if not self.cap.isOpened():
            self.cap.release()
            what = f"camera {target}" if self.live else f"video {target}"
            raise HardwareError(f"{what}: OpenCV could not open it (no such device, or no codec for it)")
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.next_id = 0
        self._timeouts = _TimeoutCounter(f"camera {target}", max_timeouts)
        self._slot: queue.Queue = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.live:
            self._thread = threading.Thread(target=self._grab, name=f"grab-{target}", daemon=True)
            self._thread.start()

    def _grab(self) -> None:
        fid = 0
        while not self._stop.is_set():
            ok, img = self.cap.read()
            if not ok:
                # a camera that stops: the reader sees timeouts, then a HardwareError
                if self._stop.wait(0.01):
                    break
                continue
            frame = Frame(img, self.clock(), fid, "BGR8", {"source": f"camera {self.target}"})
            fid += 1
            try:
                self._slot.get_nowait()  # newest wins
            except queue.Empty:
                pass
            self._slot.put_nowait(frame)

    def read(self, timeout_s: float | None = None) -> Frame:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        if self.live:
            try:
                frame = self._slot.get(timeout=timeout)
            except queue.Empty:
                self._timeouts.timeout(timeout)
            self._timeouts.ok()
            return frame
        ok, img = self.cap.read()
        if not ok or img is None:
            raise EndOfStream(f"video {self.target}: end after {self.next_id} frames")
        # the container's timestamp of the frame just decoded; some backends report 0 for
        # every frame, then the nominal rate is the best there is
        msec = float(self.cap.get(self.cv2.CAP_PROP_POS_MSEC))
        if msec > 0 or self.next_id == 0:
            t = max(0.0, msec) / 1000.0
        else:
            t = self.next_id / self.fps if self.fps > 0 else float(self.next_id)
        frame = Frame(img, t, self.next_id, "BGR8", {"source": str(self.target)})
        self.next_id += 1
        return frame

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if getattr(self, "cap", None) is not None:
            self.cap.release()
            self.cap = None


# --------------------------------------------------------------------------- recording (PNG layout)


class FrameRecorder:
    """Writes frames to a folder that :class:`administrator.recording.RecordedFrames` replays:
    one lossless PNG per frame (16-bit for RG10, keeping the raw mosaic) and ``frames.csv``
    with ids, capture times and formats (the older runs' layout; a run keeps raw chunks).
    The index is flushed per frame, so a crash loses at most the frame being written."""

    def __init__(self, folder: str | Path) -> None:
        import cv2

        self.cv2 = cv2
        self.folder = Path(folder)
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        self._fh = (self.folder / INDEX_NAME).open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(PNG_FIELDS)
        self.count = 0

    def write(self, frame: Frame) -> None:
        name = f"frames/{frame.frame_id:08d}.png"
        if not self.cv2.imwrite(str(self.folder / name), frame.image):
            raise HardwareError(f"recording {self.folder}: could not write {name}")
        self._csv.writerow([frame.frame_id, repr(frame.capture_time_s), frame.pixel_format, name])
        self._fh.flush()
        self.count += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> FrameRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


GXIPY_MISSING = (
    "the Daheng camera needs Daheng's Galaxy SDK and its Python package gxipy, which is not on "
    "PyPI: install the Galaxy SDK for your platform from Daheng Imaging (it ships gxipy under "
    "its Python folder), then `pip install` that folder into this environment"
)


class DahengSource(FrameSource):
    """A Daheng Imaging camera (the paper's MER2-230-168U3C) through the vendor's gxipy.

    Applies ``CameraConfig``: pixel format (Bayer RG10 by default), size, exposure (the
    shutter, in microseconds for the SDK), gain (dB), frame rate, white balance ratios;
    triggering and every automatic control off, so the images are what the configuration says.
    Incomplete frames (the SDK's frame status) are skipped and counted in ``incomplete``.
    """

    name = "daheng"

    def __init__(self, cfg: CameraConfig | None = None, clock: Clock = time.monotonic) -> None:
        try:
            import gxipy as gx  # vendor SDK, optional
        except ImportError:
            raise HardwareError(GXIPY_MISSING) from None
        self.gx = gx
        self.cfg = cfg or CameraConfig()
        self.clock = clock
        self.incomplete = 0
        self._timeouts = _TimeoutCounter("Daheng camera", self.cfg.max_timeouts)
        self.manager = gx.DeviceManager()
        count, infos = self.manager.update_device_list()
        if not count:
            raise HardwareError(
                "Daheng camera: gxipy found no camera (check the USB3 cable, power and that no other program holds it)"
            )
        try:
            if self.cfg.serial:
                self.cam = self.manager.open_device_by_sn(self.cfg.serial)
            else:
                if self.cfg.device_index > count:
                    raise HardwareError(
                        f"Daheng camera: device_index {self.cfg.device_index}, but only {count} camera(s) found"
                    )
                self.cam = self.manager.open_device_by_index(self.cfg.device_index)
        except HardwareError:
            raise
        except Exception as exc:  # the SDK raises its own exception types
            raise HardwareError(f"Daheng camera: could not open it ({exc})") from None
        try:
            self._configure()
            self.cam.stream_on()
        except Exception as exc:
            self._close_device()
            if isinstance(exc, HardwareError):
                raise
            raise HardwareError(f"Daheng camera: could not apply the configuration ({exc})") from None
        self.streaming = True

    def _configure(self) -> None:
        gx, cam, c = self.gx, self.cam, self.cfg
        formats = {"BayerRG10": gx.GxPixelFormatEntry.BAYER_RG10, "BayerRG8": gx.GxPixelFormatEntry.BAYER_RG8}
        if c.pixel_format not in formats:
            raise HardwareError(
                f"Daheng camera: pixel_format {c.pixel_format!r} is not a raw format it delivers "
                f"(use BayerRG10 or BayerRG8)"
            )
        cam.TriggerMode.set(gx.GxSwitchEntry.OFF)
        cam.PixelFormat.set(formats[c.pixel_format])
        cam.Width.set(c.width_px)
        cam.Height.set(c.height_px)
        cam.ExposureAuto.set(gx.GxAutoEntry.OFF)
        cam.ExposureTime.set(float(c.shutter_s * 1e6))
        cam.GainAuto.set(gx.GxAutoEntry.OFF)
        cam.Gain.set(float(c.gain_db))
        cam.BalanceWhiteAuto.set(gx.GxAutoEntry.OFF)
        for selector, ratio in zip(
            (
                gx.GxBalanceRatioSelectorEntry.RED,
                gx.GxBalanceRatioSelectorEntry.GREEN,
                gx.GxBalanceRatioSelectorEntry.BLUE,
            ),
            c.balance_ratios,
        ):
            cam.BalanceRatioSelector.set(selector)
            cam.BalanceRatio.set(float(ratio))
        cam.AcquisitionFrameRateMode.set(gx.GxSwitchEntry.ON)
        cam.AcquisitionFrameRate.set(float(c.frame_rate_hz))

    def read(self, timeout_s: float | None = None) -> Frame:
        if not getattr(self, "streaming", False):
            raise HardwareError("Daheng camera: closed")
        timeout = self.cfg.read_timeout_s if timeout_s is None else timeout_s
        deadline = self.clock() + timeout
        fmt = self.cfg.pixel_format
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                self._timeouts.timeout(timeout)
            try:
                raw = self.cam.data_stream[0].get_image(timeout=max(1, int(math.ceil(remaining * 1000))))
            except Exception as exc:
                raise HardwareError(f"Daheng camera: acquisition failed ({exc})") from None
            if raw is None:  # the SDK's timeout
                continue
            if raw.get_status() != 0:  # GX_FRAME_STATUS_SUCCESS; incomplete or lost packets
                self.incomplete += 1
                continue
            img = raw.get_numpy_array()
            if img is None:
                self.incomplete += 1
                continue
            self._timeouts.ok()
            # no copy: gxipy gives every image its own buffer, which the array keeps alive
            return Frame(
                np.ascontiguousarray(img),
                self.clock(),
                int(raw.get_frame_id()),
                fmt,
                {"source": "daheng", "device_timestamp": int(raw.get_timestamp())},
            )

    def _close_device(self) -> None:
        try:
            self.cam.close_device()
        except Exception:  # already gone; nothing more to release
            pass

    def close(self) -> None:
        if getattr(self, "streaming", False):
            self.streaming = False
            try:
                self.cam.stream_off()
            except Exception:  # a camera that has vanished cannot be stopped
                pass
            self._close_device()


# --------------------------------------------------------------------------- GenTL (harvesters)
class HarvestersSource(FrameSource):
    """Any GenICam camera through a GenTL producer (``.cti``) and the harvesters package:
    a second industrial backend (Daheng ships a GenTL producer too)."""

    name = "gentl"

    def __init__(self, cfg: CameraConfig | None = None, clock: Clock = time.monotonic) -> None:
        self.cfg = cfg or CameraConfig()
        try:
            from harvesters.core import Harvester
        except ImportError:
            raise HardwareError(
                "the GenTL backend needs the harvesters package (`pip install harvesters`) "
                "and a GenTL producer (.cti) from your camera's vendor"
            ) from None
        if not self.cfg.gentl_producer or not Path(self.cfg.gentl_producer).is_file():
            raise HardwareError(f"GenTL camera: camera.gentl_producer = {self.cfg.gentl_producer!r} is not a .cti file")
        self.clock = clock
        self._timeouts = _TimeoutCounter("GenTL camera", self.cfg.max_timeouts)
        self.h = Harvester()
        self.h.add_file(self.cfg.gentl_producer)
        self.h.update()
        if not self.h.device_info_list:
            self.h.reset()
            raise HardwareError("GenTL camera: the producer found no camera")
        create = getattr(self.h, "create", None) or self.h.create_image_acquirer
        self.ia = create(self.cfg.device_index - 1)
        nm = self.ia.remote_device.node_map
        try:
            nm.PixelFormat.value = self.cfg.pixel_format
            nm.Width.value = self.cfg.width_px
            nm.Height.value = self.cfg.height_px
            nm.ExposureAuto.value = "Off"
            nm.ExposureTime.value = float(self.cfg.shutter_s * 1e6)
            nm.GainAuto.value = "Off"
            nm.Gain.value = float(self.cfg.gain_db)
        except Exception as exc:
            self.close()
            raise HardwareError(f"GenTL camera: could not apply the configuration ({exc})") from None
        self.ia.start()
        self.next_id = 0

    def read(self, timeout_s: float | None = None) -> Frame:
        timeout = self.cfg.read_timeout_s if timeout_s is None else timeout_s
        try:
            with self.ia.fetch(timeout=timeout) as buffer:
                comp = buffer.payload.components[0]
                img = np.array(comp.data.reshape(comp.height, comp.width), copy=True)
        except Exception as exc:
            if "timeout" in type(exc).__name__.lower() or "timeout" in str(exc).lower():
                self._timeouts.timeout(timeout)
            raise HardwareError(f"GenTL camera: acquisition failed ({exc})") from None
        self._timeouts.ok()
        frame = Frame(img, self.clock(), self.next_id, self.cfg.pixel_format, {"source": "gentl"})
        self.next_id += 1
        return frame

    def close(self) -> None:
        ia = getattr(self, "ia", None)
        if ia is not None:
            try:
                ia.stop()
                ia.destroy()
            except Exception:  # a vanished device cannot be stopped
                pass
            self.ia = None
        if getattr(self, "h", None) is not None:
            self.h.reset()
            self.h = None


def read_image(path: str | Path) -> Frame:
    """One image file as a frame: a 16-bit single-channel PNG is a Bayer RG10 mosaic (values
    0..1023), an 8-bit single-channel one a Bayer RG8 mosaic, a colour one BGR8."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: not an image OpenCV can read")
    if img.ndim == 2 and img.dtype == np.uint16:
        fmt = "BayerRG10"
    elif img.ndim == 2 and img.dtype == np.uint8:
        fmt = "BayerRG8"
    elif img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] in (3, 4):
        img, fmt = np.ascontiguousarray(img[:, :, :3]), "BGR8"
    else:
        raise InputError(
            f"{path}: unsupported image ({img.dtype}, shape {img.shape}); expected a 16-bit or "
            f"8-bit mosaic or an 8-bit colour image"
        )
    return Frame(img, 0.0, 0, fmt, {"source": str(path)})


__all__ = [
    "SimulatedSource",
    "VideoSource",
    "FrameRecorder",
    "DahengSource",
    "HarvestersSource",
    "read_image",
    "GXIPY_MISSING",
]
