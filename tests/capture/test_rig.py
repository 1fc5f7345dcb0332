"""Turntable rigs: manual prompts on text streams, timed angles, a serial stepper on a pty."""

from __future__ import annotations

import io
import time

import pytest
from serial_peer import SerialPeer

from capture.errors import DeviceError
from capture.rig import ManualTurntable, SerialTurntable, TimedTurntable, Turntable, open_rig


def test_manual_prompts_and_records_the_asked_angle():
    prompt = io.StringIO()
    answers = io.StringIO("\n\n12.5\nnonsense\n\n")
    rig = ManualTurntable(prompt, answers)
    assert isinstance(rig, Turntable)
    assert rig.rotate(10) == 10
    assert rig.rotate(10) == 20
    assert rig.rotate(10) == 32.5  # the user typed the angle actually turned
    assert rig.angle_for(3, 99.0) == 32.5
    assert rig.rotate(10) == 42.5  # "nonsense" re-prompts, then Enter
    text = prompt.getvalue()
    assert text.count("rotate the turntable by 10 degrees, then press Enter") == 5
    assert "not understood: 'nonsense'" in text
    with pytest.raises(DeviceError, match="end of input"):
        rig.rotate(10)
    with pytest.raises(DeviceError, match="stopped at the turntable prompt"):
        ManualTurntable(io.StringIO(), io.StringIO("q\n")).rotate(10)


def test_timed_angle_follows_the_timestamps():
    waited = []
    rig = TimedTurntable(12.0, start_deg=5.0, sleep=waited.append)
    assert rig.angle_for(0, 100.0) == 5.0  # the first frame fixes the time origin
    assert rig.angle_for(1, 102.5) == pytest.approx(35.0)
    assert rig.angle_for(7, 130.0) == pytest.approx(365.0)
    rig.rotate(30.0)
    assert waited == [pytest.approx(2.5)]
    with pytest.raises(DeviceError, match="speed must be positive"):
        TimedTurntable(0.0)
    with pytest.raises(DeviceError, match="speed must be positive"):
        TimedTurntable(float("nan"))


def test_serial_line_protocol():
    with SerialPeer("line", banner="turntable v1 ready") as peer:
        with SerialTurntable(peer.port, baud=9600, timeout_s=2.0) as rig:
            assert rig.rotate(10) == pytest.approx(10)
            assert rig.rotate(-2.5) == pytest.approx(7.5)
            assert rig.angle_for(2, 0.0) == pytest.approx(7.5)
        assert peer.commands == ["ROT 10.0000", "ROT -2.5000"]


def test_serial_grbl_protocol_quantises_to_whole_steps():
    spd = 3200 / 360  # 1/16 microstepping, 200 steps per revolution, direct drive
    with SerialPeer("grbl", banner="Grbl 1.1h ['$' for help]") as peer:
        rig = SerialTurntable(peer.port, steps_per_deg=spd, protocol="grbl", timeout_s=2.0)
        angle = rig.rotate(10)
        rig.close()
    assert peer.commands == ["G91 G0 X89", "G4 P0"]
    assert angle == pytest.approx(89 / spd)


def test_serial_controller_refusing_a_command():
    with SerialPeer("line", reply="ERR motor stalled") as peer:
        rig = SerialTurntable(peer.port, timeout_s=2.0)
        with pytest.raises(DeviceError, match=r"refused 'ROT 10\.0000': ERR motor stalled"):
            rig.rotate(10)
        rig.close()


def test_serial_controller_that_stops_answering_times_out():
    with SerialPeer("grbl", answer=2) as peer:
        rig = SerialTurntable(peer.port, protocol="grbl", timeout_s=0.3)
        rig.rotate(5)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=r"did not answer 'G91 G0 X5' within 0\.3 s"):
            rig.rotate(5)
        assert 0.25 < time.monotonic() - t0 < 2.0
        # The rig is now known broken: it fails at once rather than waiting again.
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="did not answer"):
            rig.rotate(5)
        assert time.monotonic() - t0 < 0.2
        assert rig.angle == pytest.approx(5)
        rig.close()


def test_serial_port_missing(tmp_path):
    with pytest.raises(DeviceError, match=r"cannot open turntable serial port .*nope"):
        SerialTurntable(str(tmp_path / "nope"))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("turbo", "unknown rig 'turbo'"),
        ("timed", "needs a speed"),
        ("timed:fast", "must be a number"),
        ("serial:", "needs a port"),
        ("serial:/dev/ttyX,speed=3", "unknown serial rig option 'speed'"),
        ("serial:/dev/ttyX,baud", "must be key=value"),
        ("serial:/dev/ttyX,protocol=modbus", "protocol must be line or grbl"),
        ("serial:/dev/ttyX,steps_per_deg=-1", "steps_per_deg must be positive"),
    ],
)
def test_open_rig_rejects_bad_specs(spec, message):
    with pytest.raises(DeviceError, match=message):
        open_rig(spec)


def test_open_rig_builds_each_kind():
    assert isinstance(open_rig("manual", io.StringIO(), io.StringIO()), ManualTurntable)
    timed = open_rig("timed:7.5")
    assert isinstance(timed, TimedTurntable) and timed.deg_per_s == 7.5
    with SerialPeer("grbl") as peer:
        rig = open_rig(f"serial:{peer.port},baud=57600,steps_per_deg=2,protocol=grbl,timeout=1")
        assert isinstance(rig, SerialTurntable)
        assert (rig.baud, rig.steps_per_deg, rig.protocol, rig.timeout_s) == (57600, 2, "grbl", 1)
        assert rig.rotate(3.3) == pytest.approx(3.5)  # 7 whole half-degree steps
        rig.close()
