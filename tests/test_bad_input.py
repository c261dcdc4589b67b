"""Bounds on input: oversized ranges, hostile recordings and key files get one line and exit 2
(or, for a damaged recording, what is intact and where it broke), never a hang or a traceback."""

import json
import subprocess
import sys
import time

import pytest

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def _run(*args, timeout=60):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=timeout)


def _one_line_exit_2(p, needle):
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert len(p.stderr.strip().splitlines()) == 1 and needle in p.stderr, p.stderr[-2000:]


@pytest.mark.parametrize("args, needle", [
    (["keys", "create", "--out", "OUT", "--run", "r", "--vehicles", "0-99999999999"],
     "at most 1000"),
    (["keys", "create", "--out", "OUT", "--run", "r", "--vehicles", "0-10000000"], "at most 1000"),
    (["spawn", "--run", "r", "--connect", "tcp/127.0.0.1:9", "--vehicles", "5000",
      "--insecure"], "go up to 999"),
    (["train", "--controller", "marl-mass", "--seeds", "0-99999999"], "at most 10000"),
    (["simulate", "--faults", "compute=1e400s"], "longer than 3600 s"),
    (["simulate", "--faults", "latency=gamma:nan:10ms"], "gamma shape"),
    (["simulate", "--faults", "drop=0.1," * 8000], "at most 4096"),
    (["replay", "x.mcap", "--rate", "1e-300", "--connect", "tcp/127.0.0.1:9"], "0.001 to 1000"),
    (["evaluate", "--controller", "marl-mass", "--checkpoint", "OUT"], "not found"),
])
def test_oversized_or_non_finite_input_is_refused_at_once(args, needle, tmp_path):
    t0 = time.monotonic()
    p = _run(*[str(tmp_path / "k") if a == "OUT" else a for a in args])
    _one_line_exit_2(p, needle)
    assert time.monotonic() - t0 < 30          # (the 80 KB fault spec once took 16 s to parse)
    assert not (tmp_path / "k").exists()       # nothing written


def test_a_run_folder_before_its_first_evaluation_is_one_line(tmp_path):
    """`evaluate --checkpoint` on a training run that has not yet written its best actor."""
    (tmp_path / "metrics.csv").write_text("episode\n")
    _one_line_exit_2(_run("evaluate", "--controller", "marl-mass", "--checkpoint",
                          str(tmp_path)), "no actor-best.npz yet")


def _recording(path, **metadata):
    from v2x_mass.tools.record import Recorder
    r = Recorder(path, metadata)
    r.close()
    return path


@pytest.mark.parametrize("metadata, needle", [
    ({"run": "x", "seeds": "[0]", "policy": "idle"}, "no 'shield'"),
    ({"run": "x", "seeds": "[1.5]", "shield": "mass", "policy": "idle"}, "not a list of integers"),
    ({"run": "x", "seeds": json.dumps(list(range(100_000))), "shield": "mass", "policy": "idle"},
     "at most 10000"),
    ({"run": "x", "seeds": "[0]", "shield": "mass", "policy": "idle", "faults": "drop=2"},
     "probability"),
])
def test_hostile_recording_metadata_is_one_line(metadata, needle, tmp_path):
    p = _run("replay", "--verify", str(_recording(tmp_path / "r.mcap", **metadata)))
    _one_line_exit_2(p, needle)


def test_flipped_bytes_in_a_recording_are_found_and_the_rest_is_read(tmp_path):
    rec = tmp_path / "a.mcap"
    p = _run("run", "--processes", "2", "--policy", "random", "--record", str(rec),
             timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    whole = json.loads(_run("inspect", str(rec), "--json").stdout)
    assert whole["complete"] and whole["problem"] is None
    data = bytearray(rec.read_bytes())
    mid = len(data) // 2
    for k in range(8):
        data[mid + k] ^= 0xFF
    bad = tmp_path / "b.mcap"
    bad.write_bytes(bytes(data))
    p = _run("inspect", str(bad), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert not doc["complete"] and "near byte" in doc["problem"]
    assert 0 < doc["messages"] < whole["messages"]          # what is intact before it
    text = _run("inspect", str(bad)).stdout
    assert "INCOMPLETE" in text and "problem:" in text


def test_key_files_are_checked_against_the_authority_and_the_curve(tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519, rsa
    keys, other = tmp_path / "keys", tmp_path / "other"
    for d in (keys, other):
        assert _run("keys", "create", "--out", str(d), "--run", "r", "--vehicles",
                    "0-1").returncode == 0
    spawn = ["spawn", "--run", "r", "--connect", "tcp/127.0.0.1:9", "--vehicles", "0",
             "--keys", str(keys)]
    # a certificate (and its key) from another authority
    for f in ("vehicle-0.cert", "vehicle-0.key"):
        (keys / f).write_bytes((other / f).read_bytes())
    _one_line_exit_2(_run(*spawn), "not issued by this run's authority")
    # keys of another kind than ECDSA P-256
    pem = serialization.Encoding.PEM
    for name, key in (("RSA", rsa.generate_private_key(65537, 2048)),
                      ("Ed25519", ed25519.Ed25519PrivateKey.generate())):
        (keys / "vehicle-0.key").write_bytes(key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        _one_line_exit_2(_run(*spawn), f"{name} key, not ECDSA P-256")
        p = _run("keys", "inspect", str(keys / "vehicle-0.key"), "--json")
        assert p.returncode == 0 and json.loads(p.stdout)[0]["curve"] == name, p.stdout


def test_keys_with_digits_that_int_cannot_read_are_not_vehicles():
    """'²' and '٣' pass str.isdigit but not int(): a garbage liveliness key once gave the world a
    traceback."""
    from v2x_mass import keyspace
    for chunk in ("²", "٣", "1" * 30, "-1", "x"):
        assert keyspace.vehicle_of_token(f"v2x/r/alive/{chunk}") is None
        assert keyspace.v2v_parts(f"v2x/r/{chunk}/state") is None
    assert keyspace.vehicle_of_token("v2x/r/alive/7") == 7


def test_tls_endpoints_without_the_runs_certificates_are_one_line(tmp_path):
    """A tls/ endpoint needs the run's TLS certificates: --insecure, or a keys folder that lacks
    them (made before they existed, or damaged), is one line and exit 2 before any session."""
    keys = tmp_path / "keys"
    assert _run("keys", "create", "--out", str(keys), "--run", "r", "--vehicles", "0-3").returncode == 0
    _one_line_exit_2(_run("spawn", "--run", "r", "--connect", "tls/127.0.0.1:9", "--vehicles", "0",
                          "--insecure"), "need the run's TLS certificates")
    (keys / "tls-world.pem").unlink()
    _one_line_exit_2(_run("world", "--run", "r", "--listen", "tls/127.0.0.1:9", "--vehicles", "0-3",
                          "--keys", str(keys)), "TLS certificates for the world's router")


# -- what a newcomer hit (issue #28) ----------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (["simulate", "--video", "x.txt"], "must end in .mp4 or .gif"),
    (["simulate", "--video", "/nonexistent/dir/x.mp4"], "no folder /nonexistent/dir"),
    (["simulate", "--episodes", "100000000000000000000"], "at most 10,000,000"),
])
def test_a_bad_simulate_is_refused_before_it_runs(args, needle):
    t0 = time.monotonic()
    _one_line_exit_2(_run(*args), needle)
    assert time.monotonic() - t0 < 10          # before any episode (one takes ~1-2 s)


def test_live_on_a_busy_port_is_one_line():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        _one_line_exit_2(_run("run", "--live", f"127.0.0.1:{port}"), "cannot serve there")


def test_the_table_over_one_seed_says_it_has_no_standard_error():
    """One training seed: no SE to print (not '(0.00)'), and the paired table says why it is
    empty."""
    from v2x_mass.tools import table
    row = {"controller": "marl-mass", "paper_row": "MARL-MASS", "seeds": [0],
           "min_headway_s": 1.0, "min_headway_s_se": 0.0, "mean_speed_mps": 25.0,
           "mean_speed_mps_se": 0.0, "merge_percent": 99.0, "merge_percent_se": 0.0,
           "collisions": 0, "per_seed": {0: {"mean_speed_mps": 25.0, "merge_percent": 99.0}},
           "paper": {"min_headway_s": 1.0, "mean_speed_mps": 25.0, "merge_percent": 99.0}}
    doc = {"rows": [row]}
    text = table.markdown(doc)
    assert "(n/a)" in text and "(0.00)" not in text
    assert table.markdown_pairs(doc).startswith("(none:")


def test_refused_live_clients_are_said_once_with_the_subprotocol(caplog):
    """Clients that do not speak foxglove.sdk.v1 are refused by the SDK; stderr gets one
    line naming the subprotocol, not one line per attempt (they are counted)."""
    import logging
    import socket

    from v2x_mass.tools.live import SUBPROTOCOL, LiveView
    view = LiveView("127.0.0.1", 0)
    try:
        with caplog.at_level(logging.INFO):
            for _ in range(4):
                with socket.create_connection(("127.0.0.1", view.port), timeout=5) as s:
                    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                              b"Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
                              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n")
                    assert s.recv(64).startswith(b"HTTP/1.1 400")
            deadline = time.monotonic() + 5
            while view.refused < 4 and time.monotonic() < deadline:
                time.sleep(0.05)
        assert view.refused == 4
        said = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()
                or "handshake" in r.getMessage()]
        assert len(said) == 1 and SUBPROTOCOL in said[0], said
    finally:
        view.close()
