"""``rig bus`` and ``rig bench bus`` against real brokers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import can
import pytest

from rig.cli.main import main

pytestmark = pytest.mark.integration


@pytest.fixture(autouse=True)
def quick(monkeypatch):
    monkeypatch.setenv("RIG_BUS_IDLE_S", "0.3")
    monkeypatch.delenv("RIG_CONFIG", raising=False)


def rb(bus: str = "dcs", **kw):
    return can.Bus(interface="rigbus", channel=f"{os.environ['RIG_NAME']}/{bus}", **kw)


def test_rig_bus_stats_clients_fault_stop(capsys):
    with rb(client_name="node-a") as a, rb("harness", client_name="node-b", bit_timing=False) as b:
        for _i in range(3):
            a.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x01"))
        a.send(can.Message(arbitration_id=0x18DAF110, is_extended_id=True, data=b"\x02"))
        b.send(can.Message(arbitration_id=0x7, is_extended_id=False))
        time.sleep(0.1)

        assert main(["bus", "stats", "dcs"]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"bus dcs of rig {os.environ['RIG_NAME']} (broker pid ")
        assert "frames     4 on the bus" in out
        assert "per id     0x100 3  0x18DAF110 1" in out

        assert main(["bus", "stats", "--json"]) == 0  # every bus with a broker
        st = json.loads(capsys.readouterr().out)
        assert set(st) == {f"{os.environ['RIG_NAME']}/dcs", f"{os.environ['RIG_NAME']}/harness"}
        assert st[f"{os.environ['RIG_NAME']}/harness"]["bit_timing"] is False

        assert main(["bus", "clients", "dcs"]) == 0
        out = capsys.readouterr().out
        assert "node-a" in out and "1 client(s)" in out

        assert main(["bus", "fault", "dcs", "--drop", "12.5", "--seed", "3"]) == 0
        assert "drop 12.5 %, corrupt 0 %, delay 0 ms" in capsys.readouterr().out
        assert main(["bus", "fault", "dcs", "--clear", "--error-frames", "2"]) == 0
        assert "injected 2 error frame(s)" in capsys.readouterr().out
        assert main(["bus", "fault", "dcs", "--bus-off", "node-a"]) == 0
        assert "bus-off" in capsys.readouterr().out
        assert main(["bus", "fault", "dcs", "--recover", str(a.client_id)]) == 0
        assert "back on the bus" in capsys.readouterr().out

        assert main(["bus", "fault", "dcs", "--drop", "200"]) == 2
        err = capsys.readouterr().err
        assert err.strip() == "error: rig bus fault: --drop: expected a per cent in [0, 100], got 200"
        assert main(["bus", "fault", "dcs", "--bus-off", "nobody"]) == 2
        assert capsys.readouterr().err.count("\n") == 1
    assert main(["bus", "stats", "nosuch"]) == 2
    assert "no broker is running" in capsys.readouterr().err


def test_rig_bus_stats_reads_the_file_of_a_stopped_broker(capsys):
    with rb() as a:
        a.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert main(["bus", "stop", "dcs"]) == 0
        assert "broker stopped" in capsys.readouterr().out
        a.shutdown()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        assert main(["bus", "stats", "dcs"]) == 0
        out = capsys.readouterr().out
        if "broker not running" in out:
            break
        time.sleep(0.05)
    assert "broker not running" in out and "frames     1 on the bus" in out


@pytest.mark.slow
def test_rig_bench_bus_quick_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "bus", "--quick", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "ping-pong round trip" in p.stdout and "throughput, 1 sender -> 3 receivers" in p.stdout
    assert "[6/6]" in p.stderr
    res = json.loads(out.read_text())
    for key in ("raw", "raw_relay", "pingpong_off", "pingpong_on"):
        assert res[key]["n"] > 0 and res[key]["p50_us"] <= res[key]["p99_us"] <= res[key]["max_us"]
    for key in ("throughput_off", "throughput_on"):
        assert res[key]["lossless"] is True and res[key]["in_order"] is True
    # bit timing on: the bus, not the software, limits the rate
    assert res["throughput_on"]["pct_of_capacity"] <= 101.0
    assert set(res["ratios"]) == {"pingpong_off_p50_vs_raw", "pingpong_on_p50_vs_raw", "pingpong_off_p99_vs_raw",
                                  "pingpong_off_p50_vs_raw_relay"}


def test_rig_bench_argument_errors_are_one_line(capsys):
    # (a bare `rig bench` is valid: it runs the whole-rig benchmark)
    for argv in (["bench", "nosuch"], ["bench", "bus", "--frobnicate"]):
        with pytest.raises(SystemExit) as ei:
            main(argv)
        assert ei.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
