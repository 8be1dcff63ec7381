"""The emulator on a pseudo-terminal (``parco bus emulate`` in its own process), driven by the
unmodified SDK through pyserial and termios, and by the streamer end to end (real time)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import dynamixel_sdk as sdk
import numpy as np
import pytest
from conftest import TOY_MAP, make_traj, wave

from hardware.api import stream_trajectory
from hardware.bus import ServoNotResponding
from hardware.dynamixel import DynamixelBus
from hardware.log import read_stream_log
from hardware.stream import StreamConfig
from parco.cli import main as parco_main

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty emulator test runs on Linux")


@pytest.fixture(scope="module")
def pty_path():
    script = Path(sys.executable).with_name("parco")                   # the installed `parco` command
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "hardware.bus_cli"]
    cmd += (["bus"] if script.exists() else []) + ["emulate", "--ids", "3,7,11", "--baud", "2000000", "--max-seconds", "300"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/"), proc.stderr.read()
    yield path
    proc.terminate()
    proc.wait(timeout=5)


def _retry(fn, *args):
    """A few attempts: on a loaded 2-core box the emulator process may miss the SDK's 34 ms timeout."""
    for _ in range(4):
        out = fn(*args)
        result = out if isinstance(out, int) else out[-2]
        if result == sdk.COMM_SUCCESS:
            return out
    return out


def test_unmodified_sdk_talks_to_the_pty(pty_path):
    port = sdk.PortHandler(pty_path)
    assert port.openPort() and port.setBaudRate(2_000_000)
    ph = sdk.PacketHandler(2.0)
    try:
        model, result, error = _retry(ph.ping, port, 7)
        assert (model, result, error) == (1020, sdk.COMM_SUCCESS, 0)
        reader = sdk.GroupSyncRead(port, ph, 132, 4)
        for i in (3, 7, 11):
            reader.addParam(i)
        assert _retry(reader.txRxPacket) == sdk.COMM_SUCCESS
        assert [reader.getData(i, 132, 4) for i in (3, 7, 11)] == [2048, 2048, 2048]
        result, error = _retry(ph.write4ByteTxRx, port, 3, 112, 40000)     # beyond Profile Velocity range
        assert result == sdk.COMM_SUCCESS and error == 4                   # Data Range Error
    finally:
        port.closePort()


def test_scan_cli_and_wrong_baud(pty_path, capsys):
    assert parco_main(["bus", "scan", "--port", pty_path]) == 0
    out = capsys.readouterr().out
    assert [line.split()[3] for line in out.splitlines()] == ["3", "7", "11"]
    with DynamixelBus(pty_path, 1_000_000, latency_ms=4.0) as bus:          # servos are at 2 Mbps
        with pytest.raises(ServoNotResponding, match="baud"):
            bus.ping(3, tries=1)


def test_full_stream_over_the_pty(pty_path, tmp_path):
    (tmp_path / "m.toml").write_text(TOY_MAP)
    traj = make_traj(wave(seconds=0.4))
    cfg = StreamConfig(rate_hz=50.0, overrun_limit=10**6, bus_watchdog_20ms=50)  # tolerant of a loaded CI box
    summary = stream_trajectory(traj, tmp_path / "m.toml", port=pty_path, force=True, log_path=tmp_path / "l.jsonl",
                                config=cfg)          # a pty gets PTY_LATENCY_MS by default
    assert summary["stopped"] is None and summary["frames_sent"] + summary["frames_skipped"] == summary["frames"]
    _, recs, events = read_stream_log(tmp_path / "l.jsonl")
    assert events[-1]["event"] == "end"
    cmd = np.array([r["cmd"] for r in recs])
    assert (np.abs(np.diff(cmd, axis=0)) <= np.floor(3.84 * 651.9 / 50)).all()
    assert all(r["present"] is not None for r in recs)
