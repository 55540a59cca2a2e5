"""rig.runtime.pulse: what the loop stores is what the supervisor reads, with no write call."""

from __future__ import annotations

from rig.runtime.pulse import Pulse, read_pulse


def test_a_beat_is_read_back_through_the_file(tmp_path):
    p = tmp_path / "n.pulse"
    pulse = Pulse(p)
    try:
        assert read_pulse(p) is None  # created empty: no beat yet
        pulse.beat(1234.5)
        pulse.beat(1234.625)
        assert read_pulse(p) == (1234.625, 2)
    finally:
        pulse.close()
    assert read_pulse(p) == (1234.625, 2)  # it outlives the node, as the metrics file does


def test_a_new_pulse_starts_over_and_a_missing_or_short_file_is_none(tmp_path):
    p = tmp_path / "n.pulse"
    a = Pulse(p)
    a.beat(10.0)
    a.close()
    b = Pulse(p)  # a restarted node: its predecessor's beats do not count
    try:
        assert read_pulse(p) is None
    finally:
        b.close()
    assert read_pulse(tmp_path / "none.pulse") is None
    (tmp_path / "short.pulse").write_bytes(b"\1\2")
    assert read_pulse(tmp_path / "short.pulse") is None


def test_the_heartbeat_is_the_later_of_the_metrics_file_and_the_pulse(tmp_path):
    import os

    from rig.rundir import RunDir, heartbeat_time

    (tmp_path / "metrics").mkdir()
    m = tmp_path / "metrics" / "daq1.json"
    assert heartbeat_time(m) is None
    m.write_text("{}")
    os.utime(m, (1000.0, 1000.0))
    assert heartbeat_time(m) == 1000.0  # no pulse yet
    pulse = Pulse(m.with_suffix(".pulse"))
    try:
        pulse.beat(1003.5)  # the loop beats on while its metrics writer is held off
        assert heartbeat_time(m) == 1003.5
        os.utime(m, (1004.0, 1004.0))
        assert heartbeat_time(m) == 1004.0
        # rig status reads the same heartbeat (heartbeat_age_s) as the supervisor's watchdog
        assert RunDir("t", tmp_path).heartbeat_mtime("daq1") == 1004.0
    finally:
        pulse.close()
