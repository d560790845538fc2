"""``exolab devices``: list, check against twins, decode captures of every device family."""

from __future__ import annotations

import json

from click.testing import CliRunner

from devices.bench import typical_lpbus_stream
from devices.exo import codec as exo_codec
from devices.exo.logs import candump_line
from devices.heart.pulsesensor import encode_bpm, encode_ibi, encode_signal
from runtime.cli import cli
from scenes_spec.forceplate_wire import encode_data, encode_status


def run(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_list_json_names_every_builtin_device():
    result = run("devices", "list", "--json")
    assert result.exit_code == 0
    names = [d["name"] for d in json.loads(result.output)["devices"]]
    assert names == ["forceplate", "imu", "heart", "exo", "vr"]


def test_check_twin_streams_every_device():
    result = run("devices", "check", "--twin", "--seconds", "1.5", "--json")
    assert result.exit_code == 0, result.output
    rows = {r["device"]: r for r in json.loads(result.output)}
    assert set(rows) == {"forceplate", "imu", "heart", "exo", "vr"}
    assert all(r["ok"] for r in rows.values())
    assert 900 < rows["forceplate"]["rate_hz"] < 1100
    assert 90 < rows["imu"]["rate_hz"] < 110
    assert rows["forceplate"]["bad_frames"] == 0


def test_bad_config_is_one_line_exit_2(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[devices.plate]\nfamily = 'scale'\n")
    result = CliRunner().invoke(cli, ["devices", "list", "--config", str(cfg)])
    assert result.exit_code == 2
    assert "devices.plate.family: 'scale' is not one of" in result.output


def test_decode_lpbus_capture_with_garbage(tmp_path):
    data = b"\x00garbage\x01" + typical_lpbus_stream(50) + b"\xff\xfe"
    path = tmp_path / "imu.bin"
    path.write_bytes(data)
    report = json.loads(run("devices", "decode", "imu", str(path), "--json").output)
    assert report["frames"] == 50 and report["bad_frames"] == 0
    assert report["skipped_bytes"] == len(data) - len(typical_lpbus_stream(50))
    assert len(report["samples"]) == 50


def test_decode_pulsesensor_text(tmp_path):
    text = b"".join(encode_signal(500 + i) for i in range(20)) + encode_bpm(72) + encode_ibi(0.833)
    text += b"Zgarbage\r\n"
    path = tmp_path / "hr.txt"
    path.write_bytes(text)
    report = json.loads(run("devices", "decode", "heart", str(path), "--json").output)
    assert report["frames"] == 22 and report["bad_frames"] == 1
    assert report["samples"][-1]["type"] == "PulseIbi"


def test_decode_forceplate_frames_with_a_corrupt_one(tmp_path):
    frames = [encode_status(-551)] + [encode_data(i, i * 1_000_000, (0, 0, 700.0, 0, 0, 0))
                                      for i in range(30)]
    broken = bytearray(frames[5])
    broken[20] ^= 0xFF
    frames[5] = bytes(broken)
    path = tmp_path / "fp.bin"
    path.write_bytes(b"".join(frames))
    report = json.loads(run("devices", "decode", "forceplate", str(path), "--json").output)
    assert report["frames"] == 30 and report["bad_frames"] == 1


def test_decode_candump(tmp_path):
    lines = []
    for i in range(5):
        frame = exo_codec.encode(exo_codec.HostHeartbeat(i))
        lines.append(candump_line(100.0 + 0.02 * i, "can0", frame.arbitration_id, frame.data))
    lines.append("not a candump line")
    path = tmp_path / "exo.log"
    path.write_text("\n".join(lines) + "\n")
    report = json.loads(run("devices", "decode", "exo", str(path), "--json").output)
    assert report["frames"] == 5 and report["skipped_lines"] == 1
