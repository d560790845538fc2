"""Tests of the force-plate wire contract (scenes_spec.forceplate_wire)."""

from __future__ import annotations

import ast
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from scenes_spec import forceplate_wire as fw
from scenes_spec.forceplate_wire import (
    CommandMessage,
    DataMessage,
    HelloMessage,
    Status,
    StatusMessage,
    WireError,
)

# The golden frames printed in the module docstring.
GOLDEN_DATA = bytes.fromhex(
    "a5 5a 01 01 1a 00 e8 03 00 00 00 ca 9a 3b 00 00"
    "00 00 80 01 00 00 11 c3 00 80 5f 43 33 b3 32 44"
    "cd cc b9 42 66 66 8a c1 00 00 a0 3f b1 ed")
GOLDEN_STATUS = bytes.fromhex(
    "a5 5a 01 02 05 00 00 00 00 00 00 00 00 00 00 00"
    "00 00 d9 fd ff ff 00 7b e4")
EXAMPLE_WRENCH = (-145.0, 223.5, 714.8, 92.9, -17.3, 1.25)


def crc16_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE, independent of binascii."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# --- golden bytes --------------------------------------------------------------------


def test_golden_data_frame_encodes_and_decodes() -> None:
    frame = fw.encode_data(1000, 1_000_000_000, EXAMPLE_WRENCH, aux=0x80, sync=0x01)
    assert frame == GOLDEN_DATA
    assert len(frame) == fw.DATA_FRAME_SIZE == 46
    msg = fw.decode_frame(GOLDEN_DATA)
    assert isinstance(msg, DataMessage)
    assert (msg.counter, msg.timestamp_ns, msg.aux, msg.sync) == (1000, 10**9, 0x80, 1)
    assert msg.wrench == tuple(f32(v) for v in EXAMPLE_WRENCH)


def test_golden_status_frame() -> None:
    assert fw.encode_status(Status.STREAM_SUCCESSFUL) == GOLDEN_STATUS
    msg = fw.decode_frame(GOLDEN_STATUS)
    assert msg == StatusMessage(0, 0, -551, "")
    assert msg.name == "STREAM_SUCCESSFUL"


def test_golden_frames_are_in_the_docstring() -> None:
    doc = fw.__doc__ or ""
    for frame in (GOLDEN_DATA, GOLDEN_STATUS):
        text = frame.hex(" ")
        lines = [text[i : i + 48].strip() for i in range(0, len(text), 48)]
        for line in lines:
            assert line in doc


def test_header_layout_offsets() -> None:
    frame = GOLDEN_DATA
    assert frame[:2] == fw.SYNC == b"\xa5\x5a"
    assert frame[2] == fw.VERSION == 1
    assert frame[3] == fw.MessageType.DATA
    assert int.from_bytes(frame[4:6], "little") == 26
    assert int.from_bytes(frame[6:10], "little") == 1000
    assert int.from_bytes(frame[10:18], "little") == 10**9
    assert frame[18:20] == b"\x80\x01"
    assert struct.unpack("<6f", frame[20:44]) == tuple(f32(v) for v in EXAMPLE_WRENCH)
    assert int.from_bytes(frame[44:46], "little") == crc16_reference(frame[:44])


def test_crc_check_value_and_reference() -> None:
    assert fw.crc16_ccitt(b"123456789") == 0x29B1
    assert crc16_reference(b"123456789") == 0x29B1
    rng = np.random.default_rng(3)
    for n in (0, 1, 17, 300):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert fw.crc16_ccitt(data) == crc16_reference(data)


def test_status_codes_match_the_bertec_sdk() -> None:
    expected = {"LOOKING_FOR_DEVICES": -45, "INITIALIZING_DEVICES": -46, "DEVICES_READY": -50,
                "STREAM_SUCCESSFUL": -551, "AUTOZERO_WORKING": -51, "AUTOZERO_ZEROFOUND": -52,
                "NO_DATA_RECEIVED": -11, "DEVICE_HAS_FAULTED": -12}
    for name, code in expected.items():
        assert Status[name] == code
    assert fw.status_name(-12) == "DEVICE_HAS_FAULTED"
    assert fw.status_name(-9999) == "UNKNOWN(-9999)"


def test_plate_to_lab_axes_are_a_rotation() -> None:
    r = np.diag(fw.PLATE_TO_LAB_AXES)
    assert np.linalg.det(r) == pytest.approx(1.0)  # right-handed to right-handed
    assert fw.CHANNEL_NAMES == ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def test_module_imports_nothing_of_exolab() -> None:
    tree = ast.parse(Path(fw.__file__).read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            roots.add(node.module.split(".")[0])
    assert roots <= {"__future__", "binascii", "enum", "struct", "dataclasses", "typing"}


# --- errors --------------------------------------------------------------------------


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda b: b"\x00" + b[1:], "sync"),
    (lambda b: b[:2] + b"\x02" + b[3:], "version"),
    (lambda b: b[:-1] + bytes((b[-1] ^ 1,)), "CRC"),
    (lambda b: b[:-3], "length"),
    (lambda b: b[:5], "short"),
])
def test_decode_frame_rejects(mutate, message) -> None:
    with pytest.raises(WireError, match=message):
        fw.decode_frame(mutate(GOLDEN_DATA))


def test_encode_rejects_out_of_range() -> None:
    with pytest.raises(WireError):
        fw.encode_data(-1, 0, EXAMPLE_WRENCH)
    with pytest.raises(WireError):
        fw.encode_data(1 << 32, 0, EXAMPLE_WRENCH)
    with pytest.raises(WireError):
        fw.encode_status(1 << 31)
    with pytest.raises(WireError):
        fw.encode_hello(1000, 0.0, "x" * 300)
    with pytest.raises(WireError):
        fw.encode_frame(fw.MessageType.STATUS, 0, 0, b"\0" * (fw.MAX_PAYLOAD + 1))


def test_unknown_type_with_valid_crc_is_rejected() -> None:
    frame = fw.encode_frame(9, 0, 0, b"")
    with pytest.raises(WireError, match="unknown message type"):
        fw.decode_frame(frame)


# --- round trips ---------------------------------------------------------------------

u32 = st.integers(0, (1 << 32) - 1)
u64 = st.integers(0, (1 << 64) - 1)
u8 = st.integers(0, 255)
f32s = st.floats(width=32, allow_nan=False)
short_text = st.text(max_size=40).filter(lambda s: len(s.encode()) <= 255)


@given(u32, u64, u8, u8, st.tuples(*[f32s] * 6))
def test_data_round_trip(counter, stamp, aux, sync, wrench) -> None:
    msg = DataMessage(counter, stamp, aux, sync, *wrench)
    frame = fw.encode_message(msg)
    assert len(frame) == fw.DATA_FRAME_SIZE
    assert fw.decode_frame(frame) == msg


@given(u32, u64, st.integers(-(1 << 31), (1 << 31) - 1), short_text)
def test_status_round_trip(counter, stamp, code, text) -> None:
    msg = StatusMessage(counter, stamp, code, text)
    assert fw.decode_frame(fw.encode_message(msg)) == msg


@given(u32, u64, st.floats(1.0, 10000.0, width=32), st.floats(0.0, 0.125, width=32),
       short_text, short_text, st.lists(short_text, max_size=12))
def test_hello_round_trip(counter, stamp, rate, offset, serial, model, channels) -> None:
    msg = HelloMessage(counter, stamp, rate, offset, serial, model, tuple(channels))
    assert fw.decode_frame(fw.encode_message(msg)) == msg


@given(u32, u64, u8)
def test_command_round_trip(seq, stamp, command) -> None:
    msg = CommandMessage(seq, stamp, command)
    assert fw.decode_frame(fw.encode_message(msg)) == msg


def test_hello_defaults_and_float32_rounding() -> None:
    msg = fw.decode_frame(fw.encode_hello(1000.0, 0.015, "SN-1", "FP4060"))
    assert isinstance(msg, HelloMessage)
    assert msg.channels == fw.CHANNEL_NAMES
    assert msg.rate_hz == 1000.0
    assert math.isclose(msg.surface_offset_m, 0.015, rel_tol=1e-7)
