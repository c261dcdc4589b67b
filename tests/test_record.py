"""MCAP recording and replay: round trips, verify, diff, truncated and foreign files."""

import json
import socket
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def _run(args, timeout=600):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    out = {}
    for name, faults in (("clean", ""), ("faulty", "drop=0.3,latency=uniform:5ms:60ms,ge=0.05:0.5")):
        path = d / f"{name}.mcap"
        p = _run(["run", "--episodes", "10", "--seed", "60", "--processes", "3", "--policy",
                  "random", "--faults", faults, "--record", str(path), "--json"])
        assert p.returncode == 0, p.stderr[-2000:]
        out[name] = path
    return out


@pytest.mark.parametrize("name", ["clean", "faulty"])
def test_record_then_verify_bit_for_bit(recordings, name):
    p = _run(["replay", str(recordings[name]), "--verify", "--json"])
    doc = json.loads(p.stdout)
    assert p.returncode == 0 and doc["identical"], doc
    # 10 episodes of >= 7 CAVs, each sending a State and a ParentInputs per tick
    assert doc["messages"] > 10 * 300 * 2 * 6


def test_inspect_counts_and_drops(recordings):
    doc = json.loads(_run(["inspect", str(recordings["faulty"]), "--json"]).stdout)
    assert doc["complete"] and doc["per_kind"]["episode_start"] == 10
    assert doc["channel"]["lost"] > 0 and doc["channel"]["late"] > 0
    assert doc["metadata"]["run"]["faults"].startswith("drop=0.3")


def test_diff_finds_the_first_divergence(recordings):
    p = _run(["diff", str(recordings["clean"]), str(recordings["clean"]), "--json"])
    assert p.returncode == 0 and json.loads(p.stdout)["first_divergence"] is None
    p = _run(["diff", str(recordings["clean"]), str(recordings["faulty"]), "--json"])
    first = json.loads(p.stdout)["first_divergence"]
    assert p.returncode == 1 and first["episode"] == 0


def test_truncated_recording_is_read_up_to_its_last_chunk(recordings, tmp_path):
    data = recordings["clean"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    doc = json.loads(_run(["inspect", str(cut), "--json"]).stdout)
    full = json.loads(_run(["inspect", str(recordings["clean"]), "--json"]).stdout)
    assert not doc["complete"] and 0 < doc["messages"] < full["messages"]
    # what needs the whole recording says so in one line and exits 2 (it reported a
    # difference, or exported part of it silently)
    for args in (["replay", "--verify", str(cut)], ["diff", str(cut), str(recordings["clean"])],
                 ["export", str(cut), str(tmp_path / "out.mcap")],
                 ["replay", str(cut), "--connect", "tcp/127.0.0.1:9"]):
        p = _run(args)
        assert p.returncode == 2 and "truncated or corrupt" in p.stderr, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.mcap").exists()


def test_foreign_and_other_schema_files_fail_clearly(tmp_path, recordings):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all")
    p = _run(["inspect", str(junk)])
    assert p.returncode == 2 and "not an MCAP file" in p.stderr and "Traceback" not in p.stderr
    from v2x_mass.tools.record import Recorder
    import v2x_mass.tools.record as rec
    orig = rec.versions
    rec.versions = lambda: {**orig(), "schema_version": "99"}
    try:
        r = Recorder(tmp_path / "v99.mcap", {"run": "x"})
        r.close()
    finally:
        rec.versions = orig
    p = _run(["inspect", str(tmp_path / "v99.mcap")])
    assert p.returncode == 2 and "schema 99" in p.stderr


def test_replay_republishes_onto_zenoh(recordings, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    run = json.loads(_run(["inspect", str(recordings["clean"]), "--json"]).stdout)["metadata"]["run"]["run"]
    copy = tmp_path / "copy.mcap"
    # the recorder first: a client retries until the replay's router listens
    rec = subprocess.Popen(CLI + ["record", "--run", run, "--connect", ep, "--insecure", str(copy)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    replay = subprocess.run(CLI + ["replay", str(recordings["clean"]), "--listen", ep, "--rate",
                                   "0", "--json"], capture_output=True, text=True, timeout=180)
    rec.wait(timeout=60)
    assert rec.returncode == 0 and replay.returncode == 0, replay.stderr
    sent = json.loads(replay.stdout)["published"]
    got = json.loads(_run(["inspect", str(copy), "--json"]).stdout)["messages"]
    assert got == sent > 0


def test_export_json_and_headway_events(tmp_path):
    unsafe = tmp_path / "unsafe.mcap"
    p = _run(["run", "--seed", "1", "--processes", "2", "--shield", "none", "--policy", "random",
              "--record", str(unsafe), "--json"])
    assert p.returncode == 0, p.stderr[-1000:]
    doc = json.loads(_run(["inspect", str(unsafe), "--json"]).stdout)
    assert doc["events"]["headway_below_tau_count"] > 0      # no shield: the metric can fail
    out = tmp_path / "unsafe.json.mcap"
    assert _run(["export", str(unsafe), str(out)]).returncode == 0
    from mcap.reader import make_reader
    with out.open("rb") as fh:
        _, ch, msg = next(make_reader(fh).iter_messages())
    assert ch.message_encoding == "json" and json.loads(msg.data)["kind"]
    # the JSON copy reads back: the same events, and it still verifies bit for bit
    again = json.loads(_run(["inspect", str(out), "--json"]).stdout)
    assert again["events"] == doc["events"]
    # every message under its own kind's schema (world/control carries three kinds)
    assert again["per_kind"] == doc["per_kind"] and {"episode_start", "episode_end"} <= set(
        doc["per_kind"]), (again["per_kind"], doc["per_kind"])
    with out.open("rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages():
            assert schema.name == ch.metadata["kind"] == json.loads(msg.data)["kind"], ch.topic
    v = _run(["replay", str(out), "--verify", "--json"])
    assert v.returncode == 0 and json.loads(v.stdout)["identical"]


def test_recorder_killed_mid_run_leaves_a_readable_file(tmp_path):
    import signal
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    world = subprocess.Popen(CLI + ["world", "--run", "killrec", "--listen", ep, "--vehicles",
                                    "0-10", "--seed", "3", "--episodes", "30", "--insecure",
                                    "--json"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    path = tmp_path / "killed.mcap"
    rec = subprocess.Popen(CLI + ["record", "--run", "killrec", "--connect", ep, "--insecure",
                                  str(path)])
    agents = subprocess.Popen(CLI + ["spawn", "--run", "killrec", "--connect", ep,
                                     "--vehicles", "0-10", "--insecure"])
    deadline = time.monotonic() + 60.0        # kill once a few chunks are on disk
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 1 << 20):
        time.sleep(0.1)
    assert world.poll() is None and rec.poll() is None, "the run ended before the kill"
    rec.send_signal(signal.SIGKILL)
    rec.wait(timeout=10)
    assert world.wait(timeout=120) == 0 and agents.wait(timeout=60) == 0
    doc = json.loads(_run(["inspect", str(path), "--json"]).stdout)
    assert not doc["complete"] and doc["messages"] > 1000


def test_headway_events_count_the_obstacle_as_the_metrics_do():
    """A CAV 10 m behind the obstacle at 20 m/s has a time headway of (10 - 5) / 20 = 0.25 s in
    the metrics; the recording's events say the same (they once ignored the obstacle)."""
    import numpy as np

    from v2x_mass.simulator.metrics import gaps_ahead_m, time_headways_s
    from v2x_mass.tools.record import headway_events
    from v2x_mass import roadmap
    from v2x_mass.messages import State, encode
    x, y = roadmap.OBSTACLE_X_M - 10.0, roadmap.OBSTACLE_Y_M
    st = State(sender=3, tick=7, seq=1, send_time=0.0, x=x, y=y, heading=0.0, speed=20.0,
               course=0.0, lane=roadmap.MERGE_LANE, hl_action=1, target_lane=roadmap.MERGE_LANE)
    records = [("k", "episode_start", 0, b""), ("k", "state", 0, encode(st))]
    (event,) = headway_events(records)
    metric = time_headways_s(gaps_ahead_m([x], [y], [roadmap.MERGE_LANE], [0],
                                          (roadmap.OBSTACLE_X_M, roadmap.OBSTACLE_Y_M)), [20.0], [0.0])
    assert event["vehicle"] == 3 and event["headway_s"] == pytest.approx(0.25) == metric[0]
    assert np.isclose(metric[0], 0.25)


def test_a_recording_onto_a_full_disk_stops_says_so_once_and_degrades_the_run():
    """`run --record` onto a full disk (/dev/full: every write fails with ENOSPC): the recorder
    stops at the first failed write, one line says so, the run itself finishes and exits 3
    (degraded) with the reason in its JSON; no traceback, no hang."""
    p = _run(["run", "--insecure", "--record", "/dev/full", "--json"], timeout=120)
    assert p.returncode == 3, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.count("v2x-mass: recording stopped") == 1
    rt = json.loads(p.stdout)["runtime"]
    assert "No space left on device" in rt["recording_error"]
    assert any("the recording stopped" in d for d in rt["degraded"])
    assert json.loads(p.stdout)["episodes"][0]["ticks"] == 300
