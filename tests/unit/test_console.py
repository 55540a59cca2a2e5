"""rig.console without a rig: the membership matrix (time as input), the feed's decoding, scaling,
fault status and fault intervals from real frames of the shipped DBCs, the token file, the page
(offline: nothing fetched from elsewhere) and the one-line errors of the fault form."""

from __future__ import annotations

import stat
from pathlib import Path

import can
import pytest

from rig import faults, profile, secoc
from rig.config import load_config
from rig.console.cycles import HEARD, IDLE, LATE, LOST, CycleTracker
from rig.schedule import build_schedule

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
T0 = 1_800_000_000.0


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def sched(cfg):
    return build_schedule(cfg)


def _window(sched, owner):
    return next(w for w in sched.exclusive if w.owner == owner)


def _feed_cycle(tr, sched, t_ref, cycle, skip=(), late=()):
    """One basic cycle: REF at t_ref, every planned frame at its window's offset (``late``: after
    its Tx enable interval; ``skip``: not sent)."""
    row = tr.on_ref(t_ref, cycle, 1)
    for w in sched.exclusive:
        for s in w.slots_in(cycle):
            if w.owner in skip:
                continue
            off = w.offset_s + (w.tx_enable_s + 200e-6 if w.owner in late else 10e-6)
            tr.on_frame(s.frame_id, t_ref + off)
    return row


def test_cycle_tracker_heard_late_lost_and_gap(sched):
    tr = CycleTracker(sched)
    assert _feed_cycle(tr, sched, T0, 0) is None  # the first REF closes nothing
    row = _feed_cycle(tr, sched, T0 + sched.cycle_s, 1, skip=("daq2",), late=("act_a8",))
    assert row.cycle == 0 and not row.gap
    assert set(row.cells.values()) == {HEARD}, row.cells
    row = _feed_cycle(tr, sched, T0 + 2 * sched.cycle_s, 2)
    assert row.cycle == 1
    assert row.cells["daq2"] == LOST and row.cells["act_a8"] == LATE and row.cells["core"] == HEARD
    # the next REF three cycles later: cycle 2 had no REF after it, its cells are not judged
    row = tr.on_ref(T0 + 5 * sched.cycle_s, 5, 1)
    assert row.cycle == 2 and row.gap and set(row.cells.values()) == {IDLE}


def test_cycle_tracker_ignores_frames_before_the_first_ref(sched):
    tr = CycleTracker(sched)
    w = _window(sched, "daq1")
    tr.on_frame(w.slots[0].frame_id, T0)
    assert tr.on_ref(T0 + 0.001, 0, 1) is None


def _feed(cfg, tmp_path, sched=None):
    from rig.console.feed import Feed

    return Feed(cfg, "t", profile.load(), tmp_path, sched)


def _msg(codec, name, sigs, t, **kw):
    m = codec.encode(name, sigs, **kw)
    m.timestamp = t
    return m


def test_feed_scales_checks_validity_and_batches(cfg, tmp_path):
    feed = _feed(cfg, tmp_path)
    dcs = feed.codecs["dcs"]
    nh_design = cfg.plant.engine.nh_design_pct
    feed.on_frame("dcs", _msg(dcs, "DAQ_SPOOL", {"NH_PCT": nh_design * 1.01, "NH_VALID": 1, "NH_STATUS": 0,
                                                 "SAMPLE_SEQ": 1}, T0, counter=1), T0)
    feed.on_frame("dcs", _msg(dcs, "DAQ_SPOOL", {"NH_PCT": 50.0, "NH_VALID": 0, "NH_STATUS": 1,
                                                 "SAMPLE_SEQ": 2}, T0 + 0.01, counter=2), T0 + 0.01)
    b = feed.take()
    (t, v), = b["series"]["nh"]  # the invalid sample is no measurement
    assert t == pytest.approx(T0) and v == pytest.approx(1.0, abs=0.01)
    assert feed.take()["series"] == {}  # handed over once
    assert len(feed.history()["nh"]) == 1  # ... and kept for a page that connects later


def test_feed_fault_status_and_intervals_from_test_cmd_frames(cfg, tmp_path):
    run_dir = tmp_path / "rd"
    run_dir.mkdir(mode=0o700)
    sec = secoc.SecOC(secoc.load_or_create_key(run_dir))
    feed = _feed(cfg, run_dir)
    harness = feed.codecs["harness"]
    cat = faults.catalogue_for_config(cfg)
    req = cat.request("lock", "a8")
    now = __import__("time").time()
    for k, sigs in enumerate(faults.encode_request(req)):
        t = now - 5 + k * 0.001
        m = _msg(harness, "TEST_CMD", sigs, t, freshness=int(t * 1000), secoc=sec)
        feed.on_frame("harness", m, m.timestamp)
    fs = profile.load().fault_status
    st = {fs.mask: 1 << req.fault.code, fs.active: 1}
    msg = harness.message(fs.message)
    full = {s.name: 0 for s in msg.signals}
    full.update(st)
    feed.on_frame("harness", _msg(harness, fs.message, full, now - 4), now - 4)
    b = feed.take()
    assert b["fault_mask"] == 1 << 2 and b["active_faults"] == 1
    (iv,) = b["intervals"]
    assert iv["label"] == "lock a8" and iv["open"] and iv["t0"] == pytest.approx(now - 5, abs=0.01)


def test_token_file_is_private(tmp_path):
    from rig.console.server import make_token, write_token

    tok = make_token()
    assert len(tok) >= 40 and make_token() != tok
    p = write_token(tmp_path, tok)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_text().strip() == tok


def test_the_page_is_one_document_that_fetches_nothing_elsewhere():
    import re

    from rig.console import page

    html = page.html()
    assert "/*CONSOLE_JS*/" not in html and "/*CONSOLE_CSS*/" not in html
    assert "new EventSource(" in html and "<canvas" in html
    # no script, style, image or font from anywhere but this server
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    assert "@import" not in html and "url(http" not in html


def test_fault_form_errors_are_the_cli_lines(cfg):
    """The console parses a fault form with rig fault inject's parser and prefixes its errors the
    same way, so the page shows the line the CLI prints."""
    from rig.console.actions import prefixed
    from rig.errors import UsageError
    from rig.faults.args import request_from

    cat = faults.catalogue_for_config(cfg)
    with pytest.raises(UsageError) as ex:
        request_from(cat, "lock", "a9")
    assert prefixed("rig fault inject", ex.value) == 'rig fault inject: unknown target "a9" (did you mean "a8"?)'
    with pytest.raises(UsageError) as ex:
        request_from(cat, "loe", "a8", value="7")
    line = prefixed("rig fault inject", ex.value)
    assert line.startswith("rig fault inject: loe on a8: value") and "7" in line


def test_loopback_and_port_checks():
    from rig.console import check_port, is_loopback
    from rig.errors import UsageError

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1")
    check_port(0)
    with pytest.raises(UsageError, match="--port"):
        check_port(70000)


def test_node_rows_from_status_json():
    from rig.console.state import node_rows

    st = {"nodes": {"core": {"state": "running", "pid": 7, "restarts": 1, "lost_slots": 3,
                             "tet_us": {"p50": 1.0, "p99": 412.0, "max": 900.0}, "overruns": 0,
                             "last_exit": {"reason": "killed by SIGKILL"}}}}
    row = node_rows(st)["core"]
    assert row["tet_p99_us"] == 412.0 and row["restarts"] == 1 and row["last_exit"] == "killed by SIGKILL"


def test_can_message_helper_round_trips(cfg, tmp_path):
    """The frames these tests feed decode as the rig's own would (guards the helper above)."""
    feed = _feed(cfg, tmp_path)
    m = _msg(feed.codecs["dcs"], "CORE_SMC", {"S_1": 0.0, "S_2": 0.0, "MEMBERSHIP": 0, "SP_NH_DPCT": 0.0,
                                              "SP_PI_T_DPCT": 1.85}, T0)
    assert isinstance(m, can.Message)
    feed.on_frame("dcs", m, T0)
    (_, v), = feed.take()["series"]["pi_t_sp"]
    assert v == pytest.approx(1.85, abs=0.05)


def test_command_form_errors_are_one_line_and_nothing_is_sent(cfg, tmp_path):
    """A bad law, an out-of-range setpoint or an unknown actuator is refused before any bus is
    opened (no rig is up here: reaching the bus would fail differently)."""
    from rig.console.actions import Actions
    from rig.errors import UsageError

    a = Actions(cfg, "t", tmp_path, profile.load())
    try:
        cases = {
            "rig cmd law: unknown law 'smx'; expected one of asmc, ca, lqr, smc (did you mean 'smc'?)":
                {"kind": "law", "law": "smx"},
            "rig cmd setpoint: MON_CMD.SP_PI_T_DPCT: expected -10.24 .. 10.23 %, got 50 %":
                {"kind": "setpoint", "pi_t": "50%"},
            "rig cmd setpoint: pi_t: expected a number in %, got \"fast\"": {"kind": "setpoint", "pi_t": "fast"},
            "rig cmd fhat: unknown actuator 'a9'; expected one of wf, a8, a125": {"kind": "fhat", "act": "a9", "value": "1"},
            "rig cmd: expected setpoint, law or fhat, got ''": {},
        }
        for line, body in cases.items():
            with pytest.raises(UsageError) as ex:
                a.command(body)
            assert str(ex.value) == line
    finally:
        a.close()


def test_recordings_are_served_by_their_own_names_only(cfg, tmp_path):
    from rig.console.actions import Recording

    rec = Recording(cfg, "t", tmp_path)
    (tmp_path / "recordings").mkdir()
    good = tmp_path / "recordings" / "console-20261220-201500.log"
    good.write_text("x\n")
    (tmp_path / "secret.key").write_text("k")
    assert rec.file(good.name) == good
    for bad in ("../secret.key", "secret.key", "console-20261220-201500.log/../../secret.key", "console-1.log"):
        assert rec.file(bad) is None, bad
    assert [f["name"] for f in rec.files()] == [good.name]
    assert rec.stop() == {"ok": False, "lines": ["not recording"]}
