"""Test hosts made of Linux network namespaces: the graph on two hosts.

:class:`NetnsLab` makes N namespaces joined to the first one by veth pairs
(one /24 per link, ``10.231.<i>.1`` on the first host, ``10.231.<i>.2`` on
host i), each with only its loopback and its veth: DDS with default (SUBNET)
discovery inside them reaches the other test hosts and nothing else.  It is
removed in ``finally`` (``__exit__``) whatever happened.

The link can be made worse with what this kernel offers (docs/two_hosts.md):
- delay: ``tbf`` (no ``netem`` here) only delays a packet by the queue in front
  of it, so :meth:`NetnsLab.delay` puts a rate limit on a veth and a *filler*
  UDP flow slightly above that rate into its queue: every packet then waits
  about the tbf ``latency`` (and the filler's excess is tail-dropped);
- loss: ``iptables -m statistic --mode random`` DROP on a host's INPUT from
  its veth (:meth:`NetnsLab.drop`); on OUTPUT the sender would get EPERM
  from ``sendto`` instead of a silent loss.

Run as a module it is the filler: ``python -m tests.netns fill HOST PORT BITS_PER_S``.
No rclpy here.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping

FILLER_PORT = 9  # discard
FILLER_PACKET = 1200  # bytes of UDP payload


def netns_unavailable() -> str | None:
    """Why this machine cannot make test hosts (None when it can)."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "making network namespaces needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"q2dprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def loss_unavailable() -> str | None:
    """Why random drops cannot be made here (None when iptables' statistic match works)."""
    if shutil.which("iptables") is None:
        return "iptables is not installed (apt-get install iptables)"
    return None


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(list(cmd), capture_output=True, text=True)
    if check and out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr.strip()}")
    return out


class NetnsLab:
    """``hosts`` network namespaces, host 0 joined to each other host by a veth pair.

    Use as a context manager; names carry the PID so parallel runs never meet.
    """

    def __init__(self, hosts: int = 2, tag: str | None = None):
        if hosts < 2:
            raise ValueError("a lab needs at least two hosts")
        tag = tag or str(os.getpid() % 100000)
        self.names = [f"q2d{tag}h{i}" for i in range(hosts)]
        # veth (i): "<tag>a<i>" on host 0, "<tag>b<i>" on host i (names <= 15 chars)
        self.links = {i: (f"q{tag}a{i}", f"q{tag}b{i}") for i in range(1, hosts)}
        self.fillers: list[subprocess.Popen] = []
        self.made: list[str] = []

    # ---------------------------------------------------------------- setup
    def __enter__(self) -> NetnsLab:
        try:
            for name in self.names:
                _run("ip", "netns", "add", name)
                self.made.append(name)
                _run("ip", "-n", name, "link", "set", "lo", "up")
            for i, (near, far) in self.links.items():
                a, b = self.names[0], self.names[i]
                _run("ip", "link", "add", near, "netns", a, "type", "veth", "peer", far, "netns", b)
                _run("ip", "-n", a, "addr", "add", f"10.231.{i}.1/24", "dev", near)
                _run("ip", "-n", b, "addr", "add", f"10.231.{i}.2/24", "dev", far)
                _run("ip", "-n", a, "link", "set", near, "up")
                _run("ip", "-n", b, "link", "set", far, "up")
                # the far host's LAN is its default route (multicast discovery included)
                _run("ip", "-n", b, "route", "add", "default", "dev", far)
            if len(self.links) == 1:
                _run("ip", "-n", self.names[0], "route", "add", "default", "dev", self.links[1][0])
            else:  # several links: multicast out of the first
                _run(
                    "ip",
                    "-n",
                    self.names[0],
                    "route",
                    "add",
                    "224.0.0.0/4",
                    "dev",
                    self.links[1][0],
                )
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the fillers and delete every namespace made (their veths go with them)."""
        for proc in self.fillers:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.fillers.clear()
        for name in reversed(self.made):
            _run("ip", "netns", "del", name, check=False)
        self.made.clear()

    # ---------------------------------------------------------------- use
    def prefix(self, host: int) -> list[str]:
        """The command prefix that runs a program on ``host``."""
        return ["ip", "netns", "exec", self.names[host]]

    def address(self, host: int, link: int = 1) -> str:
        return f"10.231.{link if host == 0 else host}.{1 if host == 0 else 2}"

    def device(self, host: int, link: int = 1) -> str:
        return self.links[link][0] if host == 0 else self.links[host][1]

    @staticmethod
    def host_env(env: Mapping[str, str]) -> dict[str, str]:
        """``env`` for a node on a test host: default (SUBNET) discovery, UDP only.

        SUBNET is safe here: a test host has no interface but its loopback and veth.
        UDP only because the namespaces still share ``/dev/shm``; hosts do not."""
        out = dict(env)
        out["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        out["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        return out

    def delay(self, host: int, rate_mbit: float, latency_ms: float, overfill: float = 1.01):
        """Queueing delay of about ``latency_ms`` on ``host``'s veth, out of it.

        tbf at ``rate_mbit`` with a queue of ``latency_ms`` (its byte limit),
        kept full by a filler flow at ``overfill`` times the rate to the peer's
        discard port; packets beyond the limit are dropped (tail drop)."""
        dev = self.device(host)
        name = self.names[host]
        _run(
            "tc", "-n", name, "qdisc", "replace", "dev", dev, "root", "tbf",
            "rate", f"{rate_mbit}mbit", "burst", "5kb", "latency", f"{latency_ms}ms",
        )  # fmt: skip
        peer = self.address(1 if host == 0 else 0)
        bits = rate_mbit * 1e6 * overfill
        cmd = [
            *self.prefix(host),
            sys.executable,
            "-m",
            "tests.netns",
            "fill",
            peer,
            str(FILLER_PORT),
        ]
        cwd = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        proc = subprocess.Popen([*cmd, str(bits)], cwd=cwd, stdout=subprocess.DEVNULL)
        self.fillers.append(proc)

    def drop(self, host: int, probability: float) -> None:
        """Drop UDP packets arriving at ``host`` over its veth with ``probability``."""
        name = self.names[host]
        _run(
            "ip", "netns", "exec", name, "iptables", "-A", "INPUT", "-i", self.device(host),
            "-p", "udp", "!", "--dport", str(FILLER_PORT),
            "-m", "statistic", "--mode", "random", "--probability", f"{probability:.4f}",
            "-j", "DROP",
        )  # fmt: skip

    def dropped(self, host: int) -> int:
        """Packets ``host``'s random-drop rule has dropped so far (0 without one)."""
        out = _run("ip", "netns", "exec", self.names[host], "iptables", "-L", "INPUT", "-v", "-n",
                   "-x", check=False).stdout  # fmt: skip
        total = 0
        for line in out.splitlines():
            if "statistic" in line and "DROP" in line:
                total += int(line.split()[0])
        return total

    def link_stats(self, host: int) -> dict[str, int]:
        """Packets and bytes through ``host``'s veth (``ip -s link``) and tbf drops."""
        name, dev = self.names[host], self.device(host)
        text = _run("ip", "-n", name, "-s", "link", "show", dev).stdout.split()
        # "... RX: bytes packets errors dropped ... <numbers> TX: bytes packets ... <numbers>"
        rx = text.index("RX:")
        tx = text.index("TX:")
        rx_vals = [t for t in text[rx:tx] if t.isdigit()]
        tx_vals = [t for t in text[tx:] if t.isdigit()]
        stats = {
            "rx_bytes": int(rx_vals[0]),
            "rx_packets": int(rx_vals[1]),
            "tx_bytes": int(tx_vals[0]),
            "tx_packets": int(tx_vals[1]),
        }
        qdisc = _run("tc", "-n", name, "-s", "qdisc", "show", "dev", dev).stdout
        found = re.search(r"dropped (\d+)", qdisc)
        stats["qdisc_dropped"] = int(found.group(1)) if found else 0
        return stats


def fill(host: str, port: int, bits_per_s: float) -> None:
    """Send UDP at ``bits_per_s`` to ``host:port`` until stopped (SIGTERM) or orphaned.

    A lab killed before its ``close()`` (SIGKILL, or SIGTERM to a process without a
    handler) leaves its fillers to init: they stop then instead of taking CPU for good."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    parent = os.getppid()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    payload = b"\0" * FILLER_PACKET
    per_s = bits_per_s / (8 * (FILLER_PACKET + 28))  # + IP and UDP headers
    start, sent = time.monotonic(), 0
    while True:
        due = int((time.monotonic() - start) * per_s)
        while sent < due:
            try:
                sock.sendto(payload, (host, port))
            except OSError:
                pass  # a full queue (ENOBUFS) is what we want
            sent += 1
        if os.getppid() != parent:
            sys.exit(0)
        time.sleep(0.002)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "fill":
        fill(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]))
    else:
        sys.exit("usage: python -m tests.netns fill HOST PORT BITS_PER_S")
