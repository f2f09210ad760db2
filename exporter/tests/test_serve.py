"""`cedm serve` end to end over stdio, a unix socket and UDP on loopback, with the real server
(CEDM_BIN, set by `make test-py`). Every loop is bounded in count, every socket has a timeout."""

import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cedm_export import client as cl
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "zoo" / "dt-hopper-demo.f16.safetensors"
TRAJ = ROOT / "zoo" / "hopper-demo.trajectory.safetensors"
BIN = os.environ.get("CEDM_BIN")
pytestmark = pytest.mark.skipif(not BIN, reason="set CEDM_BIN to the cedm binary (make test-py does)")
STEPS = 300


def f32(rows):
    return np.asarray(rows, dtype=np.float32)


@pytest.fixture(scope="module")
def traj():
    t = load_file(str(TRAJ))
    n = min(STEPS, len(t["rewards"]))
    return t["observations"][:n].astype(np.float32), t["actions"][:n].astype(np.float32), t["rewards"][:n]


def replay(feed):
    out = subprocess.run(
        [BIN, "replay", "--policy", str(POLICY), "--trajectory", str(TRAJ), "--feed", feed, "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return f32(json.loads(out.stdout)["actions"])


def drive(c, traj, feed_recorded=False):
    """Steps over the recorded observations, last reward = the recorded one; the served actions."""
    obs, acts, rews = traj
    c.reset()
    served = []
    for t in range(len(obs)):
        served.append(c.step(obs[t], float(rews[t - 1]) if t else 0.0))
        if feed_recorded:
            c.feed(acts[t])
    return f32(served)


@pytest.fixture
def unix_server(tmp_path):
    path = tmp_path / "cedm.sock"
    proc = subprocess.Popen([BIN, "serve", "--policy", str(POLICY), "--unix", str(path)], stderr=subprocess.PIPE)
    for _ in range(200):  # up to 10 s for the socket to appear
        if path.exists():
            break
        time.sleep(0.05)
    assert path.exists(), "the server did not bind its socket"
    yield path, proc
    proc.kill()
    proc.wait(timeout=10)


def test_stdio_serves_the_actions_of_replay(traj):
    # the server only sees observations and rewards, so its context holds its own actions:
    # `cedm replay --feed own`; with FEED of the recorded actions it is `--feed recorded`
    with cl.Client.stdio([BIN, "serve", "--policy", str(POLICY), "--stdio"]) as c:
        h = c.hello()
        assert (h.state_dim, h.act_dim, h.conditioning, h.arch) == (11, 3, "return", "dt")
        own = drive(c, traj)
        assert np.array_equal(own, replay("own")[: len(own)])
        rec = drive(c, traj, feed_recorded=True)
        assert np.array_equal(rec, replay("recorded")[: len(rec)])
    assert c.proc.returncode == 0  # end of input ends the server cleanly


def raw(sock, msg):
    """Send one framed message on a stream socket and return the reply bytes."""
    sock.sendall(struct.pack("<I", len(msg)) + msg)
    n = struct.unpack("<I", recv_exact(sock, 4))[0]
    return recv_exact(sock, n)


def recv_exact(sock, n):
    b = b""
    while len(b) < n:
        chunk = sock.recv(n - len(b))
        assert chunk, "the server closed the connection"
        b += chunk
    return b


def error_code(reply):
    with pytest.raises(cl.ServerError) as e:
        cl.parse_reply(reply)
    return e.value.name


def test_unix_bad_messages_are_answered_and_the_server_keeps_serving(unix_server, traj):
    path, proc = unix_server
    obs = traj[0]
    with cl.Client.unix(path) as c:
        s = c.sock
        good_step = cl.message(cl.STEP, struct.pack("<d11f", 0.0, *obs[0]))
        assert error_code(raw(s, good_step)) == "no_episode"
        assert error_code(raw(s, cl.message(cl.FEED, struct.pack("<3f", 0, 0, 0)))) == "no_episode"
        c.reset()
        cases = {
            "short": b"\x01\x03",
            "short ": b"",
            "version": cl.message(cl.HELLO, version=9),
            "kind": cl.message(0x42),
            "length": cl.message(cl.STEP, struct.pack("<d10f", 0.0, *obs[0][:10])),
            "length ": cl.message(cl.STEP, struct.pack("<d12f", 0.0, *obs[0], 1.0)),
            "length  ": cl.message(cl.RESET, b"\x00" * 3),
            "refused": cl.message(cl.STEP, struct.pack("<d11f", 0.0, math.nan, *obs[0][1:])),
            "refused ": cl.message(cl.FEED, struct.pack("<3f", 0.0, 3e38, 0.0)),
            "length   ": cl.message(cl.HELLO, b"\x00"),
            "too_long": cl.message(cl.STEP, b"\x00" * (70 * 1024)),
        }
        for want, msg in cases.items():
            assert error_code(raw(s, msg)) == want.strip(), want
            assert c.step(obs[0]) is not None  # still serving on the same connection
        assert proc.poll() is None


def test_unix_disconnect_mid_episode_frees_the_session(unix_server, traj):
    path, proc = unix_server
    obs = traj[0]
    for _ in range(3):  # three clients leave mid-episode, one after the other and at once
        c = cl.Client.unix(path)
        c.reset()
        for t in range(20):
            c.step(obs[t])
        c.close()
    a, b = cl.Client.unix(path), cl.Client.unix(path)
    a.reset()
    a.step(obs[0])
    a.sock.shutdown(socket.SHUT_RDWR)  # gone without a word, mid-episode
    a.close()
    with b:
        served = drive(b, traj)  # a fresh session of its own: the actions of a whole replay
    assert np.array_equal(served, replay("own")[: len(served)])
    assert proc.poll() is None


def test_udp_serves_and_answers_bad_datagrams(traj):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen(
        [BIN, "serve", "--policy", str(POLICY), "--udp", f"127.0.0.1:{port}"], stderr=subprocess.PIPE
    )
    try:
        assert b"listening" in proc.stderr.readline()
        with cl.Client.udp(port) as c:
            assert c.hello().act_dim == 3
            for bad, want in [
                (b"\x01", "short"),
                (cl.message(cl.HELLO, version=0), "version"),
                (b"\x01\x03\x00\x00" + b"\x00" * 20000, "too_long"),
            ]:
                c.sock.sendto(bad, ("127.0.0.1", port))
                assert error_code(c.sock.recvfrom(1 << 17)[0]) == want
            served = drive(c, traj)
        assert np.array_equal(served, replay("own")[: len(served)])
        assert proc.poll() is None
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_reset_takes_a_target_return():
    with cl.Client.stdio([BIN, "serve", "--policy", str(POLICY), "--stdio"]) as c:
        h = c.hello()
        c.reset(h.target_return)
        a0 = c.step([0.0] * 11)
        c.reset(h.target_return * 10)
        a1 = c.step([0.0] * 11)
        assert a0 != a1  # the return-to-go token changed
        with pytest.raises(cl.ServerError) as e:
            c.reset(math.inf)
        assert e.value.name == "conditioning"


def test_the_gymnasium_example_runs_an_episode():
    example = ROOT / "examples" / "python" / "gym_client.py"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "exporter"))
    out = subprocess.run(
        [sys.executable, "-W", "ignore", str(example), "--cedm", BIN, "--policy", str(POLICY), "--episodes", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    assert "serving dt: S=11 A=3" in out.stdout and "episode 0:" in out.stdout, out.stdout


def test_the_gymnasium_example_finds_its_defaults_from_any_folder_or_says_what_is_missing(tmp_path):
    example = ROOT / "examples" / "python" / "gym_client.py"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "exporter"))
    run = [sys.executable, "-W", "ignore", str(example), "--episodes", "1"]
    if Path(BIN).resolve() == (ROOT / "target" / "release" / "cedm").resolve():
        out = subprocess.run(run, capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
        assert out.returncode == 0 and "episode 0:" in out.stdout, out.stderr
    out = subprocess.run(
        run + ["--cedm", str(tmp_path / "nope")], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"error: no cedm binary at {tmp_path / 'nope'}: build it with" in out.stderr


def test_udp_drops_a_silent_peers_episode(traj):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen(
        [BIN, "serve", "--policy", str(POLICY), "--udp", f"127.0.0.1:{port}", "--idle-timeout-s", "1"],
        stderr=subprocess.PIPE,
    )
    try:
        assert b"listening" in proc.stderr.readline()
        with cl.Client.udp(port) as c:
            c.reset()
            c.step(traj[0][0])
            time.sleep(2.5)  # past the idle timeout and a sweep
            with pytest.raises(cl.ServerError) as e:
                c.step(traj[0][1])
            assert e.value.name == "no_episode"  # a fresh session: the old episode was freed
            assert "session expired after 1 s without a message" in e.value.text
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_the_65th_unix_client_is_told_busy(unix_server):
    path, proc = unix_server
    held = [cl.Client.unix(path) for _ in range(64)]
    try:
        for c in held:
            c.hello()
        late = cl.Client.unix(path)
        # the server's unasked reply is there, and the server has closed its end: writing
        # first would be a BrokenPipeError; the client reads the reply and raises it
        assert select.select([late.sock], [], [], 10)[0], "the busy reply came"
        time.sleep(0.2)
        with pytest.raises(cl.ServerError) as e, late:
            late.hello()
        assert e.value.name == "busy" and "64 clients are connected" in e.value.text
    finally:
        for c in held:
            c.close()
    assert proc.poll() is None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_unix_stops_on_a_signal_answering_what_was_sent_and_removing_its_socket(unix_server, traj, sig):
    path, proc = unix_server
    obs = traj[0]
    n = 900  # below max_ep_len: each is an ACTION
    with cl.Client.unix(path) as c:
        c.reset()
        s = c.sock
        frames = b"".join(
            struct.pack("<I", 4 + 8 + 44) + cl.message(cl.STEP, struct.pack("<d11f", 0.0, *obs[t % len(obs)]))
            for t in range(n)
        )
        s.sendall(frames)
        proc.send_signal(sig)  # while most are still queued
        for t in range(n):
            (size,) = struct.unpack("<I", recv_exact(s, 4))
            kind, p = cl.parse_reply(recv_exact(s, size))
            assert kind == cl.ACTION and struct.unpack_from("<I", p)[0] == t
    assert proc.wait(timeout=30) == 0
    assert not path.exists(), "the socket was removed"
    assert b"removed" in proc.stderr.read()
    # and the next server starts on the same path
    again = subprocess.Popen([BIN, "serve", "--policy", str(POLICY), "--unix", str(path)], stderr=subprocess.PIPE)
    try:
        assert b"listening" in again.stderr.readline()
        with cl.Client.unix(path) as c:
            assert c.hello().act_dim == 3
    finally:
        again.kill()
        again.wait(timeout=10)


def test_stdio_client_of_a_server_that_failed_says_its_status(tmp_path):
    missing = tmp_path / "missing.safetensors"
    with pytest.raises(ConnectionError) as e:
        with cl.Client.stdio([BIN, "serve", "--policy", str(missing), "--stdio"]) as c:
            c.proc.wait(timeout=30)  # gone before the first request: its stdin is a broken pipe
            c.hello()
    assert type(e.value) is ConnectionError, repr(e.value)  # not a BrokenPipeError
    assert "exited with status 1" in str(e.value)
    # one traceback: no BrokenPipeError printed "during handling" of another
    assert e.value.__context__ is None or e.value.__suppress_context__


def test_udp_client_retries_with_the_same_id_and_skips_stale_replies():
    """Against a peer that drops the first datagram and answers the second twice, the first
    time with a stale id: the client resends the same request and takes only its own reply."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(20)
    got = []

    def serve():
        for i in range(2):
            msg, addr = peer.recvfrom(1 << 16)
            got.append(msg)
            if i == 1:
                rid = cl.reply_id(msg)
                peer.sendto(cl.with_id(cl.message(cl.RESET_OK), rid + 100), addr)  # stale
                peer.sendto(cl.with_id(cl.message(cl.RESET_OK), rid), addr)

    t = threading.Thread(target=serve)
    t.start()
    try:
        with cl.Client.udp(peer.getsockname()[1], timeout=0.5, tries=3) as c:
            c.reset()
    finally:
        t.join(timeout=30)
        peer.close()
    assert len(got) == 2 and got[0] == got[1] and cl.reply_id(got[0]) != 0
    with cl.Client.udp(port=9, timeout=0.2, tries=2) as c:  # nobody there
        with pytest.raises(TimeoutError, match="in 2 tries of 0.2 s"):
            c.hello()
