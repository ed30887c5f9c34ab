"""Two hosts on one machine: a pair of Linux network namespaces joined by a veth pair.

The simulator runs in one namespace and the policy in the other, so their DDS traffic
crosses a real (virtual) Ethernet link between two IP addresses, as between two hosts.
Each namespace holds only its loopback and its end of the link, with no default route:
nothing they send can leave the pair. Fast DDS would still carry the data through shared
memory (/dev/shm is shared by the namespaces), so `VethLink.env` sets
FASTDDS_BUILTIN_TRANSPORTS=UDPv4 on both sides.

Discovery takes one of two forms, as on a real network:
- multicast: DDS's default (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET), with a multicast route
  on the link;
- static: multicast blocked (no multicast route), each side told the other's address with
  ROS_STATIC_PEERS and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.

Needs root and iproute2 (`netns_unavailable` says why not otherwise). Used by
tests/test_netns.py and `bench_latency.py --link`.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

DISCOVERY = ("multicast", "static")
SUBNET = "10.231.0.{}/30"  # the link's two addresses: .1 the simulator's, .2 the policy's
SIDES = ("sim", "policy")


def _ip(*args: str) -> str:
    """`ip ARGS`'s stdout; RuntimeError with its stderr if it fails."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip() or f'status {done.returncode}'}")
    return done.stdout


def netns_unavailable() -> str | None:
    """Why two network namespaces cannot be made on this machine, or None if they can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root (`ip netns add`)"
    probe = f"aus-probe-{secrets.token_hex(3)}"
    try:
        _ip("netns", "add", probe)
    except RuntimeError as error:
        return f"cannot create a network namespace: {error}"
    _ip("netns", "del", probe)
    return None


@dataclass(frozen=True)
class VethLink:
    """The two namespaces (`namespace[side]`), their link ends (`device[side]`) and addresses."""

    namespace: dict[str, str]
    device: dict[str, str]
    address: dict[str, str]
    discovery: str

    def prefix(self, side: str) -> list[str]:
        """The command prefix that runs a program in `side`'s namespace (it execs the program: same PID, same signals)."""
        return ["ip", "netns", "exec", self.namespace[side]]

    def env(self, side: str, base: dict) -> dict:
        """The environment of `side`'s process: `base` with UDP only and, for static discovery, the peer's address."""
        env = {**base, "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
        if self.discovery == "static":
            (peer,) = (s for s in SIDES if s != side)
            env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_STATIC_PEERS=self.address[peer])
        return env

    def bytes_sent(self, side: str) -> int:
        """Bytes `side` has sent over the link so far (the kernel's counter of its link end)."""
        (stats,) = json.loads(_ip("-n", self.namespace[side], "-j", "-s", "link", "show", self.device[side]))
        return stats["stats64"]["tx"]["bytes"]

    def addresses(self, side: str) -> dict[str, list[str]]:
        """`side`'s network interfaces and their addresses."""
        found = json.loads(_ip("-n", self.namespace[side], "-j", "addr", "show"))
        return {i["ifname"]: [a["local"] for a in i["addr_info"]] for i in found}

    def routes(self, side: str) -> list[str]:
        """`side`'s IPv4 routes' destinations."""
        return [r["dst"] for r in json.loads(_ip("-n", self.namespace[side], "-j", "route", "show"))]


@contextmanager
def veth_link(discovery: str = "multicast") -> Iterator[VethLink]:
    """Two fresh namespaces joined by a veth pair for the duration of the block, removed afterwards
    (deleting a namespace also deletes its end of the link, and the peer end with it)."""
    if discovery not in DISCOVERY:
        raise ValueError(f"discovery must be one of {DISCOVERY}, got {discovery!r}")
    tag = secrets.token_hex(3)
    link = VethLink(
        namespace={side: f"aus-{tag}-{side}" for side in SIDES},
        device={side: f"aus{tag}{side[0]}" for side in SIDES},  # at most 15 characters
        address={side: SUBNET.format(k + 1).split("/")[0] for k, side in enumerate(SIDES)},
        discovery=discovery,
    )
    made: list[str] = []
    try:
        for side in SIDES:
            _ip("netns", "add", link.namespace[side])
            made.append(link.namespace[side])
        sim, policy = SIDES
        _ip("link", "add", link.device[sim], "netns", link.namespace[sim],
            "type", "veth", "peer", "name", link.device[policy], "netns", link.namespace[policy])  # fmt: skip
        for k, side in enumerate(SIDES):
            ns, dev = link.namespace[side], link.device[side]
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", SUBNET.format(k + 1), "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            if discovery == "multicast":
                _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)
        yield link
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def namespaces() -> list[str]:
    """The names of this machine's network namespaces."""
    return [line.split()[0] for line in _ip("netns", "list").splitlines() if line.strip()]
