"""Force-plate codec: a resynchronising frame parser and the plate <-> lab wrench maths (pure).

The wire format, the plate frame (Bertec: x anterior, y right, z down, wrench *on* the plate
at the transducer origin) and the plate -> lab mapping are stated once in
:mod:`scenes_spec.forceplate_wire`; this module implements them.

Centre of pressure (plate frame, contact surface a height ``h`` above the transducer
origin, i.e. at ``z_plate = -h``)::

    COPx = (-h Fx - My) / Fz          COPy = (-h Fy + Mx) / Fz
    Tz   = Mz - COPx Fy + COPy Fx     (free moment, about z_plate)

It follows from ``M = r x F + (0, 0, Tz)`` with ``r = (COPx, COPy, -h)``. Lab frame (x
anterior, y left, z up, origin at the surface centre), ground reaction on the subject::

    grf = (-Fx, +Fy, +Fz)     cop_lab = (COPx, -COPy)     free_moment_lab = Tz

COP and free moment are undefined (NaN) unless ``Fz > fz_min_n`` (default 20 N; the Bertec
SDK autozero uses 40 N): with nobody on the plate the division amplifies noise without bound.
"""

from __future__ import annotations

import binascii
import math
from typing import NamedTuple

import numpy as np

from scenes_spec.forceplate_wire import (
    DATA_FRAME,
    DATA_PAYLOAD_SIZE,
    HEADER_SIZE,
    MAX_PAYLOAD,
    SYNC,
    VERSION,
    DataMessage,
    Message,
    MessageType,
    WireError,
    decode_payload,
)

__all__ = [
    "DEFAULT_FZ_MIN_N",
    "FrameParser",
    "LabWrench",
    "cop",
    "free_moment",
    "lab_to_plate",
    "plate_to_lab",
    "plate_to_lab_arrays",
]

DEFAULT_FZ_MIN_N = 20.0
"""Vertical force below which COP and free moment are not computed, N."""

_SYNC0 = SYNC[0]
_VERSION_BYTE = bytes((VERSION,))
_TYPES = frozenset(int(t) for t in MessageType)
_DATA = int(MessageType.DATA)
_CRC_AND_HEADER = HEADER_SIZE + 2


# --------------------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------------------


class FrameParser:
    """Incremental, resynchronising parser of the force-plate wire protocol.

    Feed it whatever the transport returns (any split); it keeps a partial frame between
    calls. A candidate starts at every ``A5 5A`` pair and is accepted only if its version,
    type and length are valid and its CRC matches. After a rejection the search restarts one
    byte after the rejected sync, so garbage or a truncated frame never costs the following
    good frame. It never raises on bad input.

    Parameters
    ----------
    max_payload : int
        Largest payload length accepted, bytes.

    Attributes
    ----------
    good_frames : int
        Frames accepted (all types); ``data_frames`` of them DATA.
    bad_crc : int
        Complete candidates with a valid header whose CRC does not match.
    bad_header : int
        Candidates with sync and version right but an unknown type or impossible length
        (a corrupted header byte).
    bad_payload : int
        CRC-valid frames whose payload does not decode (malformed strings, ...).
    truncated_frames : int
        Candidates still incomplete at :meth:`flush` or :meth:`reset`.
    false_syncs : int
        ``A5 5A`` pairs not followed by the version byte: stray bytes inside data, not
        counted in :attr:`bad_frames`.
    skipped_bytes : int
        Bytes belonging to no accepted frame (after :meth:`flush`, bytes fed = bytes of
        accepted frames + ``skipped_bytes``).
    """

    __slots__ = (
        "_pending",
        "bad_crc",
        "bad_header",
        "bad_payload",
        "data_frames",
        "false_syncs",
        "good_frames",
        "max_payload",
        "skipped_bytes",
        "truncated_frames",
    )

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= 0xFFFF:
            raise ValueError(f"max_payload must be in 0..65535, got {max_payload}")
        self.max_payload = max_payload
        self._pending = b""
        self.good_frames = 0
        self.data_frames = 0
        self.bad_crc = 0
        self.bad_header = 0
        self.bad_payload = 0
        self.truncated_frames = 0
        self.false_syncs = 0
        self.skipped_bytes = 0

    @property
    def bad_frames(self) -> int:
        """Rejected candidates that looked like frames: CRC, header, payload, truncated."""
        return self.bad_crc + self.bad_header + self.bad_payload + self.truncated_frames

    @property
    def pending_bytes(self) -> int:
        """Bytes held back as the start of an incomplete frame."""
        return len(self._pending)

    def counts(self) -> dict[str, int]:
        """All counters as a dict (for health reports)."""
        return {name: getattr(self, name) for name in (
            "good_frames", "data_frames", "bad_crc", "bad_header", "bad_payload",
            "truncated_frames", "false_syncs", "skipped_bytes")}

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """Add received bytes; return the messages they complete, in stream order."""
        buffer = self._pending + bytes(data) if self._pending else bytes(data)
        return self._scan(buffer, final=False)

    def flush(self) -> list[Message]:
        """End of stream: resolve the held-back tail (an incomplete frame counts as truncated)."""
        buffer, self._pending = self._pending, b""
        return self._scan(buffer, final=True)

    def reset(self) -> list[Message]:
        """Start a new stream (after a reconnect); counters are kept. Same as :meth:`flush`."""
        return self.flush()

    def _scan(self, buffer: bytes, *, final: bool) -> list[Message]:
        out: list[Message] = []
        append = out.append
        find = buffer.find
        crc = binascii.crc_hqx
        unpack_data = DATA_FRAME.unpack_from
        make_data = DataMessage._make
        max_payload = self.max_payload
        end = len(buffer)
        view = memoryview(buffer)
        good = data_count = bad_crc = bad_header = bad_payload = truncated = false = skipped = 0
        pos = 0
        while True:
            start = find(SYNC, pos)
            if start < 0:
                # a lone trailing A5 may be the first half of the next sync
                keep = 1 if (not final and end > pos and buffer[end - 1] == _SYNC0) else 0
                skipped += end - pos - keep
                pos = end - keep
                break
            skipped += start - pos
            if start + HEADER_SIZE > end:  # header incomplete
                if not final:
                    pos = start
                    break
                truncated += 1
                skipped += 1
                pos = start + 1
                continue
            if buffer[start + 2] != VERSION:
                false += 1
                skipped += 1
                pos = start + 1
                continue
            mtype = buffer[start + 3]
            length = buffer[start + 4] | (buffer[start + 5] << 8)
            if (mtype not in _TYPES or length > max_payload
                    or (mtype == _DATA and length != DATA_PAYLOAD_SIZE)):
                bad_header += 1
                skipped += 1
                pos = start + 1
                continue
            body_end = start + HEADER_SIZE + length
            frame_end = body_end + 2
            if frame_end > end:  # body incomplete
                if not final:
                    pos = start
                    break
                truncated += 1
                skipped += 1
                pos = start + 1
                continue
            if crc(view[start:body_end], 0xFFFF) != buffer[body_end] | (buffer[body_end + 1] << 8):
                bad_crc += 1
                skipped += 1
                pos = start + 1
                continue
            if mtype == _DATA:
                append(make_data(unpack_data(buffer, start)[4:]))
                data_count += 1
            else:
                counter = int.from_bytes(buffer[start + 6 : start + 10], "little")
                stamp = int.from_bytes(buffer[start + 10 : start + 18], "little")
                try:
                    append(decode_payload(mtype, counter, stamp,
                                          buffer[start + HEADER_SIZE : body_end]))
                except WireError:
                    bad_payload += 1
                    skipped += 1
                    pos = start + 1
                    continue
            good += 1
            pos = frame_end
        view.release()
        self._pending = buffer[pos:] if pos < end else b""
        self.good_frames += good
        self.data_frames += data_count
        self.bad_crc += bad_crc
        self.bad_header += bad_header
        self.bad_payload += bad_payload
        self.truncated_frames += truncated
        self.false_syncs += false
        self.skipped_bytes += skipped
        return out


# --------------------------------------------------------------------------------------
# Wrench maths
# --------------------------------------------------------------------------------------


def cop(fx: float | np.ndarray, fy: float | np.ndarray, fz: float | np.ndarray,
        mx: float | np.ndarray, my: float | np.ndarray, h: float = 0.0, *,
        fz_min_n: float = DEFAULT_FZ_MIN_N) -> tuple:
    """Centre of pressure in the plate frame (Bertec formula, z down).

    .. math:: x = (-h F_x - M_y) / F_z, \\qquad y = (-h F_y + M_x) / F_z

    Parameters
    ----------
    fx, fy, fz : float or array
        Force on the plate at the transducer origin, plate axes, N (standing: ``fz > 0``).
    mx, my : float or array
        Moments about the transducer origin, N m.
    h : float
        Height of the contact surface above the transducer origin, m (>= 0).
    fz_min_n : float
        Below this ``fz`` the COP is NaN.

    Returns
    -------
    (copx, copy) : floats or arrays
        m, plate frame, NaN where ``fz <= fz_min_n``. Floats for scalar input.
    """
    fx_a, fy_a, fz_a, mx_a, my_a = (np.asarray(v, dtype=float) for v in (fx, fy, fz, mx, my))
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (-h * fx_a - my_a) / fz_a
        y = (-h * fy_a + mx_a) / fz_a
    bad = ~(fz_a > fz_min_n)
    x = np.where(bad, np.nan, x)
    y = np.where(bad, np.nan, y)
    if x.ndim == 0:
        return float(x), float(y)
    return x, y


def free_moment(fx: float | np.ndarray, fy: float | np.ndarray, mz: float | np.ndarray,
                copx: float | np.ndarray, copy: float | np.ndarray) -> float | np.ndarray:
    """Free moment about the vertical through the COP: ``Tz = Mz - COPx Fy + COPy Fx`` [N m].

    All inputs in the plate frame; the result is also the free moment *on the subject* about
    lab +z (see the module docstring).
    """
    return mz - copx * fy + copy * fx


class LabWrench(NamedTuple):
    """Ground reaction on the subject in lab axes (x anterior, y left, z up).

    Forces in N, COP in m on the plate surface (NaN when unloaded), free moment in N m.
    """

    grf_x_n: float
    grf_y_n: float
    grf_z_n: float
    cop_x_m: float
    cop_y_m: float
    free_moment_nm: float
    loaded: bool


def plate_to_lab(fx: float, fy: float, fz: float, mx: float, my: float, mz: float,
                 h: float = 0.0, fz_min_n: float = DEFAULT_FZ_MIN_N) -> LabWrench:
    """Plate-frame wrench (on the plate) -> lab-frame GRF on the subject, COP, free moment.

    Scalar, pure-Python fast path for per-frame use (about 1 us).

    .. math::
        grf = (-F_x, F_y, F_z), \\quad
        cop = (COP_x, -COP_y), \\quad T_z = M_z - COP_x F_y + COP_y F_x

    ``loaded`` is ``fz > fz_min_n``; COP and free moment are NaN otherwise.
    """
    if fz > fz_min_n:
        x = (-h * fx - my) / fz
        y = (-h * fy + mx) / fz
        return LabWrench(-fx, fy, fz, x, -y, mz - x * fy + y * fx, True)
    nan = math.nan
    return LabWrench(-fx, fy, fz, nan, nan, nan, False)


def plate_to_lab_arrays(wrench: np.ndarray, h: float = 0.0,
                        fz_min_n: float = DEFAULT_FZ_MIN_N) -> dict[str, np.ndarray]:
    """Vectorised :func:`plate_to_lab` for an ``(n, 6)`` array of (Fx, Fy, Fz, Mx, My, Mz).

    Returns a dict of arrays keyed like :class:`LabWrench` (``loaded`` boolean).
    """
    w = np.asarray(wrench, dtype=float).reshape(-1, 6)
    fx, fy, fz, mx, my, mz = w.T
    x, y = cop(fx, fy, fz, mx, my, h, fz_min_n=fz_min_n)
    return {
        "grf_x_n": -fx, "grf_y_n": fy.copy(), "grf_z_n": fz.copy(),
        "cop_x_m": x, "cop_y_m": -y, "free_moment_nm": free_moment(fx, fy, mz, x, y),
        "loaded": fz > fz_min_n,
    }


def lab_to_plate(grf_x: float | np.ndarray, grf_y: float | np.ndarray,
                 grf_z: float | np.ndarray, cop_x: float | np.ndarray,
                 cop_y: float | np.ndarray, h: float = 0.0,
                 free_moment_nm: float | np.ndarray = 0.0) -> np.ndarray:
    """Lab-frame GRF on the subject acting at the COP -> plate-frame wrench (the inverse).

    The plate feels ``F = -grf`` at ``r = (cop_x, cop_y, h)`` from the transducer origin
    (lab axes; the origin is ``h`` below the surface)::

        M_lab = r x F_lab + (0, 0, T),   then  v_plate = diag(1, -1, -1) v_lab

    with ``T = -free_moment_nm`` the free moment on the plate about lab +z.

    Returns
    -------
    ndarray, shape (..., 6)
        (Fx, Fy, Fz, Mx, My, Mz) in N and N m, plate frame.
    """
    gx, gy, gz, x, y, tz = (np.asarray(v, dtype=float) for v in (
        grf_x, grf_y, grf_z, cop_x, cop_y, free_moment_nm))
    out = np.empty((*np.broadcast_shapes(gx.shape, gy.shape, gz.shape, x.shape, y.shape,
                                         tz.shape), 6))
    f_x, f_y, f_z = -gx, -gy, -gz  # force on the plate, lab axes
    out[..., 0] = f_x
    out[..., 1] = -f_y
    out[..., 2] = -f_z
    out[..., 3] = y * f_z - h * f_y
    out[..., 4] = -(h * f_x - x * f_z)
    out[..., 5] = -(x * f_y - y * f_x - tz)
    return out
