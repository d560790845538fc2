"""Bertec Device SDK backend (ctypes) behind the same interface as the wire driver.

**Untested against hardware.** Only the missing-library path is covered by tests: no
BertecDevice library or plate was available. The structure layouts and signatures follow the
public SDK 2.56 header (``bertecif.h``: ``bertec_DataFrame`` = ``int deviceCount`` then per
device ``{int count; float data[32]}`` and ``{u64 timestamp, eventCounter, frameCounter;
u8 auxData, syncData}``, ``#pragma pack(8)``); check them against the header shipped with
the installed SDK before the first session.

Use on the acquisition PC (the SDK is Windows-only until Bertec confirms Linux support; it
needs the FTDI D2XX driver). Life cycle::

    connect()    load BertecDevice (MissingDependencyError when absent), bertec_Init,
                 register the status and data callbacks, bertec_Start, wait for
                 DEVICES_READY, read serial, model and channel names
    start(sink)  a worker thread calls bertec_StartDataStream (SDK 2.56 forbids it inside a
                 callback) and then processes the frames the callbacks queue
    stop()       bertec_StopDataStream, join the worker;  close()  bertec_Stop, bertec_Close

Callbacks only copy values into a queue (they run on SDK threads and must return fast);
everything else happens on the worker thread. Channels are found by name (Fx, Fy, Fz, Mx, My,
Mz, case-insensitive) and taken as Bertec's calibrated plate frame (z down), exactly like the
wire protocol, so the processing of :mod:`devices.forceplate.base` applies unchanged. The SDK
covering-thickness correction is *not* used (``surface_offset_m`` is applied here instead, so
it is never applied twice). Device time: by default ``frameCounter / rate`` (documented as
monotonic per output frame); ``timestamp_source="timestamp"`` uses the hardware timestamp
times ``timestamp_unit_ns`` (unit unverified).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import queue
import sys
import threading
from typing import Any

from devices.core import Clock, DeviceError, MissingDependencyError, SampleSink
from devices.forceplate.base import PlateDriverBase
from devices.forceplate.state import PlateState
from scenes_spec.forceplate_wire import CHANNEL_NAMES, DataMessage, HelloMessage, Status

__all__ = ["BertecSdkDriver", "load_bertec_library"]

MAX_CHANNELS = 32
LIBRARY_NAMES = ("BertecDevice", "BertecDevice64", "libBertecDevice")


class _ChannelData(ctypes.Structure):
    _fields_ = [("count", ctypes.c_int), ("data", ctypes.c_float * MAX_CHANNELS)]


class _AdditionalData(ctypes.Structure):
    _fields_ = [("timestamp", ctypes.c_uint64), ("eventCounter", ctypes.c_uint64),
                ("frameCounter", ctypes.c_uint64), ("auxData", ctypes.c_ubyte),
                ("syncData", ctypes.c_ubyte)]


class _DeviceData(ctypes.Structure):
    _fields_ = [("channelData", _ChannelData), ("additionalData", _AdditionalData)]


class _DataFrameHead(ctypes.Structure):
    _fields_ = [("deviceCount", ctypes.c_int), ("device", _DeviceData * 0)]


class _DataStreamControl(ctypes.Structure):
    _fields_ = [("size", ctypes.c_int), ("syncPinMode", ctypes.c_int),
                ("auxPinMode", ctypes.c_int), ("internalClockSource", ctypes.c_int),
                ("internalClockFrequency", ctypes.c_float),
                ("deviceFilterBitmask", ctypes.c_uint)]


_FUNCTYPE = ctypes.WINFUNCTYPE if sys.platform == "win32" else ctypes.CFUNCTYPE  # type: ignore[attr-defined]
_StatusCallback = _FUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p)
_DataCallback = _FUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(_DataFrameHead),
                          ctypes.c_void_p)


def load_bertec_library(path: str | None = None) -> ctypes.CDLL:
    """Load the BertecDevice library from ``path`` or the system search path.

    Raises
    ------
    MissingDependencyError
        When no library can be loaded; the message says what to install.
    """
    candidates: list[str] = []
    if path:
        candidates.append(path)
    else:
        for name in LIBRARY_NAMES:
            found = ctypes.util.find_library(name)
            if found:
                candidates.append(found)
        candidates += ["BertecDevice.dll", "libBertecDevice.so"]
    errors = []
    loader = ctypes.WinDLL if sys.platform == "win32" else ctypes.CDLL  # type: ignore[attr-defined]
    for candidate in candidates:
        if os.sep in candidate and not os.path.exists(candidate):
            errors.append(f"{candidate}: no such file")
            continue
        try:
            return loader(candidate)
        except OSError as exc:
            errors.append(f"{candidate}: {exc}")
    raise MissingDependencyError(
        "Bertec Device SDK library not found (tried " + "; ".join(errors) + "). Install the "
        "Bertec Device SDK (BertecDevice.dll with the FTDI D2XX driver) on the acquisition "
        "PC and pass library_path, or use backend='wire' with a network bridge.")


def _declare(lib: Any) -> None:
    handle = ctypes.c_void_p
    lib.bertec_Init.restype = handle
    lib.bertec_Init.argtypes = []
    for fn in ("bertec_Close", "bertec_Start", "bertec_Stop", "bertec_GetStatus",
               "bertec_GetDeviceCount", "bertec_StopDataStream", "bertec_ZeroNow"):
        getattr(lib, fn).restype = ctypes.c_int
        getattr(lib, fn).argtypes = [handle]
    lib.bertec_RegisterStatusCallback.argtypes = [handle, _StatusCallback, ctypes.c_void_p]
    lib.bertec_UnregisterStatusCallback.argtypes = [handle, _StatusCallback, ctypes.c_void_p]
    lib.bertec_RegisterDataStreamCallback.argtypes = [handle, _DataCallback, ctypes.c_void_p]
    lib.bertec_UnregisterDataStreamCallback.argtypes = [handle, _DataCallback, ctypes.c_void_p]
    lib.bertec_StartDataStream.argtypes = [handle, ctypes.POINTER(_DataStreamControl)]
    lib.bertec_StartDataStream.restype = ctypes.c_int
    for fn in ("bertec_GetDeviceSerialNumber", "bertec_GetDeviceModelNumber"):
        getattr(lib, fn).argtypes = [handle, ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t]
        getattr(lib, fn).restype = ctypes.c_int
    lib.bertec_GetDeviceChannelCount.argtypes = [handle, ctypes.c_int]
    lib.bertec_GetDeviceChannelCount.restype = ctypes.c_int
    lib.bertec_GetDeviceChannelName.argtypes = [handle, ctypes.c_int, ctypes.c_int,
                                                ctypes.c_char_p, ctypes.c_size_t]
    lib.bertec_GetDeviceChannelName.restype = ctypes.c_int


class BertecSdkDriver(PlateDriverBase):
    """Force plate through the Bertec Device SDK (see the module docstring).

    Parameters
    ----------
    name : str
        Device name.
    library_path : str, optional
        Path of BertecDevice.dll / .so (default: the system search path).
    device_index : int
        Which device of the SDK's data frame to use.
    rate_hz : float
        Delivered rate (the hardware runs at 1000 Hz; averaging lowers it).
    surface_offset_m : float
        Height of the contact surface above the transducer origin, m.
    ready_timeout_s : float
        Wait for DEVICES_READY at connect.
    timestamp_source : {"frame_counter", "timestamp"}
        Device time from the frame counter (default) or the hardware timestamp.
    timestamp_unit_ns : int
        Nanoseconds per hardware timestamp unit (``timestamp_source="timestamp"``).
    **kwargs
        Processing options of :class:`~devices.forceplate.base.PlateDriverBase`.
    """

    def __init__(self, name: str, *, library_path: str | None = None, device_index: int = 0,
                 clock: Clock | None = None, rate_hz: float = 1000.0,
                 surface_offset_m: float = 0.0, ready_timeout_s: float = 15.0,
                 timestamp_source: str = "frame_counter", timestamp_unit_ns: int = 1_000_000,
                 **kwargs: Any) -> None:
        super().__init__(name, clock=clock, rate_hz=rate_hz, surface_offset_m=surface_offset_m,
                         **kwargs)
        if timestamp_source not in ("frame_counter", "timestamp"):
            raise ValueError("timestamp_source must be 'frame_counter' or 'timestamp'")
        self.library_path = library_path
        self.device_index = device_index
        self.ready_timeout_s = ready_timeout_s
        self.timestamp_source = timestamp_source
        self.timestamp_unit_ns = timestamp_unit_ns
        self._lib: Any = None
        self._handle: int | None = None
        self._indices: tuple[int, ...] = tuple(range(6))
        self._queue: queue.Queue[tuple[str, Any, int]] = queue.Queue(maxsize=100_000)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.dropped_in_callback = 0
        self._status_cb = _StatusCallback(self._on_status)
        self._data_cb = _DataCallback(self._on_data)

    # ------------------------------------------------------------------ SDK callbacks
    def _on_status(self, _handle: Any, status: int, _user: Any) -> None:
        try:
            self._queue.put_nowait(("status", int(status), self.clock.now_ns()))
        except queue.Full:
            self.dropped_in_callback += 1

    def _on_data(self, _handle: Any, frame: Any, _user: Any) -> None:
        now = self.clock.now_ns()
        try:
            head = frame.contents
            if self.device_index >= head.deviceCount:
                return
            base = ctypes.addressof(head) + _DataFrameHead.device.offset
            dev = _DeviceData.from_address(base + self.device_index * ctypes.sizeof(_DeviceData))
            ch = dev.channelData
            extra = dev.additionalData
            values = tuple(float(ch.data[i]) for i in self._indices)
            item = (int(extra.frameCounter), int(extra.timestamp), int(extra.auxData),
                    int(extra.syncData), values)
            self._queue.put_nowait(("data", item, now))
        except queue.Full:
            self.dropped_in_callback += 1

    # ------------------------------------------------------------------ life cycle
    def connect(self) -> None:
        if self._handle is not None:
            return
        lib = load_bertec_library(self.library_path)
        _declare(lib)
        handle = lib.bertec_Init()
        if not handle:
            raise DeviceError(f"{self.name}: unable to initialise the Bertec Device Library "
                              "(possible missing FTD2XX install)")
        self._lib, self._handle = lib, handle
        now = self.clock.now_ns()
        self.note_state(self.machine.on_event(PlateState.CONNECTING, now, "bertec_Start"), now)
        lib.bertec_RegisterStatusCallback(handle, self._status_cb, None)
        lib.bertec_RegisterDataStreamCallback(handle, self._data_cb, None)
        lib.bertec_Start(handle)
        deadline = self.clock.now_ns() + int(self.ready_timeout_s * 1e9)
        while self.machine.state is not PlateState.READY:
            if self.clock.now_ns() > deadline:
                self.close()
                raise DeviceError(f"{self.name}: no DEVICES_READY within "
                                  f"{self.ready_timeout_s:g} s")
            self._drain(timeout_s=0.05)
            if self.machine.state is PlateState.NO_DEVICES:
                self.close()
                raise DeviceError(f"{self.name}: the Bertec SDK found no devices")
        self._read_device()

    def _read_device(self) -> None:
        lib, handle, index = self._lib, self._handle, self.device_index
        buf = ctypes.create_string_buffer(64)
        lib.bertec_GetDeviceSerialNumber(handle, index, buf, 64)
        serial = buf.value.decode(errors="replace")
        lib.bertec_GetDeviceModelNumber(handle, index, buf, 64)
        model = buf.value.decode(errors="replace")
        names = []
        for ch in range(max(0, lib.bertec_GetDeviceChannelCount(handle, index))):
            lib.bertec_GetDeviceChannelName(handle, index, ch, buf, 64)
            names.append(buf.value.decode(errors="replace"))
        lookup = {n.strip().lower(): i for i, n in enumerate(names)}
        missing = [n for n in CHANNEL_NAMES if n.lower() not in lookup]
        if missing:
            raise DeviceError(f"{self.name}: device channels {names} lack {missing}")
        self._indices = tuple(lookup[n.lower()] for n in CHANNEL_NAMES)
        hello = HelloMessage(0, 0, float(self.rate_hz or 1000.0), self.surface_offset_m,
                             serial, model, tuple(names))
        self.handle_hello(hello, self.clock.now_ns())

    def configure(self) -> None:
        if self.hello is None:
            raise DeviceError(f"{self.name}: configure() before connect()")
        self.setup_stream(self.hello.rate_hz, self.hello.surface_offset_m)

    def start(self, sink: SampleSink) -> None:
        if self._handle is None:
            raise DeviceError(f"{self.name}: start() before connect()")
        self._sink = self.guard_sink(sink)
        self.publish_info()
        self._stop.clear()
        self._running.set()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-bertec",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        control = _DataStreamControl(ctypes.sizeof(_DataStreamControl), 0, 0, 0, 1000.0, 0)
        code = self._lib.bertec_StartDataStream(self._handle, ctypes.byref(control))
        if code not in (0, Status.STREAM_SUCCESSFUL):
            self.handle_status(int(code), "bertec_StartDataStream failed", None,
                               self.clock.now_ns())
        while not self._stop.is_set():
            self._drain(timeout_s=0.1)
            self.check_silence(self.clock.now_ns())
        self._running.clear()

    def _drain(self, timeout_s: float) -> None:
        try:
            kind, item, host_ns = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            if kind == "status":
                self.handle_status(item, "", None, host_ns)
            else:
                counter, stamp, aux, sync, values = item
                if self.timestamp_source == "timestamp":
                    device_ns = stamp * self.timestamp_unit_ns
                else:
                    device_ns = int(counter * 1e9 / (self.rate_hz or 1000.0))
                self.handle_data(DataMessage(counter & 0xFFFFFFFF, device_ns, aux, sync,
                                             *values), host_ns)
            try:
                kind, item, host_ns = self._queue.get_nowait()
            except queue.Empty:
                return

    def stop(self) -> None:
        self._stop.set()
        if self._handle is not None and self._lib is not None:
            self._lib.bertec_StopDataStream(self._handle)
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._thread = None
        self._running.clear()

    def close(self) -> None:
        self.stop()
        lib, handle = self._lib, self._handle
        self._handle = None
        if lib is not None and handle is not None:
            lib.bertec_UnregisterStatusCallback(handle, self._status_cb, None)
            lib.bertec_UnregisterDataStreamCallback(handle, self._data_cb, None)
            lib.bertec_Stop(handle)
            lib.bertec_Close(handle)
        now = self.clock.now_ns()
        self.note_state(self.machine.on_event(PlateState.DISCONNECTED, now, "closed"), now)
