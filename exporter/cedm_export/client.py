"""A client for `cedm serve` (protocol version 1, docs/protocol.md), standard library only.

    from cedm_export.client import Client
    with Client.stdio(["cedm", "serve", "--policy", "zoo/dt-hopper-demo.f16.safetensors", "--stdio"]) as c:
        info = c.hello()                 # dims, conditioning, architecture
        c.reset()                        # or c.reset(target_return=3600.0)
        action = c.step(obs, last_reward)  # a list of act_dim floats

Transports: `Client.stdio(argv)` starts the server as a child and talks over its stdin/stdout,
`Client.unix(path)` connects to `cedm serve --unix PATH`, `Client.udp(port)` to
`cedm serve --udp 127.0.0.1:PORT`. Stream transports put a little-endian u32 length before each
message; a UDP datagram is one message. An ERROR reply raises `ServerError(code, text)`, a
server that is gone or silent `ConnectionError` / `TimeoutError` saying so.

Each request carries an id (the header's u16, counted up from 1) that the reply echoes. Over UDP
a request without a reply in `timeout` seconds is sent again with the same id, up to `tries`
times: the server answers a repeated id with its last reply, without stepping twice.
"""

from __future__ import annotations

import select
import socket
import struct
import subprocess
from dataclasses import dataclass

VERSION = 1
HELLO, RESET, STEP, FEED = 0x01, 0x02, 0x03, 0x04
HELLO_OK, RESET_OK, ACTION, FEED_OK, ERROR = 0x81, 0x82, 0x83, 0x84, 0xFF
CODES = {
    1: "short",
    2: "version",
    3: "kind",
    4: "length",
    5: "too_long",
    6: "no_episode",
    7: "refused",
    8: "episode_over",
    9: "conditioning",
    10: "busy",
}


class ServerError(Exception):
    """The server answered with an ERROR message."""

    def __init__(self, code: int, text: str):
        super().__init__(f"{CODES.get(code, code)} ({code}): {text}")
        self.code = code
        self.name = CODES.get(code, str(code))
        self.text = text


@dataclass
class Hello:
    state_dim: int
    act_dim: int
    context_len: int
    max_ep_len: int
    conditioning: str  # "return" or "histogram"
    n_bins: int
    target_return: float  # the policy file's own target (NaN for histogram policies)
    arch: str


def message(kind: int, payload: bytes = b"", version: int = VERSION) -> bytes:
    return struct.pack("<BBH", version, kind, 0) + payload


def parse_reply(msg: bytes) -> tuple[int, bytes]:
    """(kind, payload) of a reply; raises ServerError for an ERROR reply."""
    if len(msg) < 4:
        raise ConnectionError(f"a reply of {len(msg)} bytes is shorter than the header")
    version, kind, _ = struct.unpack_from("<BBH", msg)
    if version != VERSION:
        raise ConnectionError(f"the server speaks protocol version {version}, this client {VERSION}")
    payload = msg[4:]
    if kind == ERROR:
        (code,) = struct.unpack_from("<H", payload)
        raise ServerError(code, payload[2:].decode("utf-8", "replace"))
    return kind, payload


def with_id(msg: bytes, request_id: int) -> bytes:
    """`msg` with its header's id set."""
    return msg[:2] + struct.pack("<H", request_id) + msg[4:] if len(msg) >= 4 else msg


def reply_id(msg: bytes) -> int:
    return struct.unpack_from("<H", msg, 2)[0] if len(msg) >= 4 else 0


class _Stream:
    """Length-prefixed messages over a pair of byte streams. `sock`: the socket under them, to
    read a reply the server sent unasked (`busy`) before writing; `gone`: what to say when the
    other end is gone (a server process that exited says its status)."""

    def __init__(self, reader, writer, sock=None, gone=None):
        self.reader, self.writer, self.sock = reader, writer, sock
        self.gone = gone or (lambda: "the server closed the connection")

    def exchange(self, msg: bytes, request_id: int) -> bytes:
        # a server that will not serve this connection says so unasked, then closes it
        if self.sock is not None and select.select([self.sock], [], [], 0)[0]:
            self._unasked()
        try:
            self.writer.write(struct.pack("<I", len(msg)) + msg)
            self.writer.flush()
        except (BrokenPipeError, ConnectionResetError):
            if self.sock is not None:
                self._unasked()
            raise ConnectionError(self.gone()) from None
        return self.recv()

    def _unasked(self) -> None:
        """Read the reply waiting before any request: the server's ERROR is raised."""
        try:
            parse_reply(self.recv())
        except (BrokenPipeError, ConnectionResetError):
            raise ConnectionError(self.gone()) from None
        raise ConnectionError("the server sent a reply before any request")

    def _read(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.reader.read(n - len(out))
            if not chunk:
                raise ConnectionError(self.gone())
            out += chunk
        return out

    def recv(self) -> bytes:
        (n,) = struct.unpack("<I", self._read(4))
        return self._read(n)


class _Datagram:
    """One message per datagram; a request without a reply is sent again (same id)."""

    def __init__(self, sock: socket.socket, addr, timeout: float, tries: int):
        self.sock, self.addr, self.timeout, self.tries = sock, addr, timeout, tries

    def exchange(self, msg: bytes, request_id: int) -> bytes:
        for _ in range(self.tries):
            self.sock.sendto(msg, self.addr)
            self.sock.settimeout(self.timeout)
            try:
                while True:
                    reply = self.sock.recvfrom(1 << 17)[0]
                    # 0: a server from before request ids, which echoes none
                    if reply_id(reply) in (request_id, 0):
                        return reply
                    # a late reply to an earlier try of an earlier request: not this one's
            except TimeoutError:
                continue
        raise TimeoutError(
            f"no reply from udp {self.addr[0]}:{self.addr[1]} in {self.tries} tries of "
            f"{self.timeout} s; is `cedm serve --udp` running there?"
        )


class Client:
    """One episode state on the server: hello, reset, then step until the episode ends."""

    def __init__(self, transport, closer=None):
        self.t = transport
        self._close = closer
        self._id = 0
        self.info: Hello | None = None

    # transports -----------------------------------------------------------------------------
    @classmethod
    def stdio(cls, argv: list[str], timeout: float = 10.0) -> Client:
        proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE)

        def gone():
            try:
                rc = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                return "the server closed its output but did not exit"
            return f"`{' '.join(map(str, argv))}` exited with status {rc} (its error is on stderr)"

        def close():
            try:
                proc.stdin.close()
            except BrokenPipeError:
                pass  # the server is gone already; its status was said
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

        c = cls(_Stream(proc.stdout, proc.stdin, gone=gone), close)
        c.proc = proc
        return c

    @classmethod
    def unix(cls, path: str, timeout: float = 10.0) -> Client:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(timeout)
        s.connect(str(path))
        f = s.makefile("rwb")
        c = cls(_Stream(f, f, sock=s), lambda: (f.close(), s.close()))
        c.sock = s
        return c

    @classmethod
    def udp(cls, port: int, host: str = "127.0.0.1", timeout: float = 1.0, tries: int = 4) -> Client:
        """`timeout` seconds for each of `tries` sends of a request."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(timeout)
        s.bind(("127.0.0.1", 0))
        c = cls(_Datagram(s, (host, port), timeout, tries), s.close)
        c.sock = s
        return c

    def close(self) -> None:
        if self._close:
            self._close()
            self._close = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # requests -------------------------------------------------------------------------------
    def request(self, msg: bytes, expect: int) -> bytes:
        """Send a raw message (its id set here) and return the payload of the reply of kind
        `expect`."""
        self._id = self._id % 0xFFFF + 1
        kind, payload = parse_reply(self.t.exchange(with_id(msg, self._id), self._id))
        if kind != expect:
            raise ConnectionError(f"expected a reply of kind 0x{expect:02x}, got 0x{kind:02x}")
        return payload

    def hello(self) -> Hello:
        p = self.request(message(HELLO), HELLO_OK)
        s, a, k, m, cond, n_bins, target = struct.unpack_from("<IIIIB3xId", p)
        self.info = Hello(s, a, k, m, "histogram" if cond else "return", n_bins, target, p[32:].decode())
        return self.info

    def reset(self, target_return: float | None = None) -> None:
        payload = b"" if target_return is None else struct.pack("<d", target_return)
        self.request(message(RESET, payload), RESET_OK)

    def step(self, observation, last_reward: float = 0.0) -> list[float]:
        obs = [float(v) for v in observation]
        p = self.request(message(STEP, struct.pack(f"<d{len(obs)}f", float(last_reward), *obs)), ACTION)
        n = (len(p) - 4) // 4
        return list(struct.unpack_from(f"<{n}f", p, 4))

    def feed(self, action) -> None:
        """Replace the newest step's action in the server's context with the one actually taken."""
        act = [float(v) for v in action]
        self.request(message(FEED, struct.pack(f"<{len(act)}f", *act)), FEED_OK)
