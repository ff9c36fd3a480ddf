"""python-can's `udp_multicast` interface as a CAN bus between processes on one machine
without CAN (a `rodfeed run` served by a `rodfeed sim-rig`, interfaces §11).

python-can sends each frame as a UDP datagram to a multicast group (the channel) and
receives what the group's members send. Left as it is, that is a bus on the local
network, and three of its habits do not suit a bus on one machine:

* **It leaves the machine.** The default groups are site- and organisation-scoped, sent
  out of the interface the route names. Here a channel that is a name (the configured
  default `rodfeed`, or `rig-a`) is mapped to an *interface-local* IPv6 group, ff11::/16
  (RFC 4291 scope 1): Linux loops such datagrams back to this machine's members and
  drops them before any wire (net/ipv6/ip6_output.c, "invalid scope"), and sends no MLD
  report for them. Different names are different buses, as with `virtual`. A channel
  that is an IP multicast address is used as given: the integrator asked for a network.
* **Every group is heard on the port.** Linux delivers a datagram for any group that any
  socket on the machine joined to every socket bound to the port (IP(V6)_MULTICAST_ALL,
  on by default), so two buses would hear each other: the port's socket is set to hear
  its own group only.
* **A sender hears itself** (multicast loopback), unlike SocketCAN: the port drops its
  own frames by a tag it puts in the frame's `channel` field, which python-can carries.

Needs `msgpack` (python-can's `multicast` extra) and a machine with an IPv6 multicast
route (any network interface that is up; a network namespace with only `lo` has none).
"""

from __future__ import annotations

import contextlib
import hashlib
import ipaddress
import logging
import socket
import uuid

import can

from drivers.can import CanOpenError

log = logging.getLogger(__name__)

INTERFACE = "udp_multicast"
# The scope-1 (interface-local) prefix, transient (flag T): never routed off the machine.
_LOCAL_PREFIX = bytes((0xFF, 0x11, 0x00, 0x00))
# linux/in.h and linux/in6.h; Python's socket module names neither.
_IP_MULTICAST_ALL = 49
_IPV6_MULTICAST_ALL = 29
# Datagrams already queued for other groups before the option took effect: at most this
# many are read away at opening.
_DRAIN_MAX = 10_000


def group_for(channel: str) -> str:
    """The multicast group of a channel: an IP multicast address as it is, a name as an
    interface-local IPv6 group derived from it (the same in every process)."""
    try:
        address = ipaddress.ip_address(channel)
    except ValueError:
        digest = hashlib.sha256(channel.encode()).digest()
        return str(ipaddress.IPv6Address(_LOCAL_PREFIX + digest[:12]))
    if not address.is_multicast:
        raise CanOpenError(
            f"udp_multicast channel {channel!r} is an address but not a multicast one; give "
            "a name (a bus on this machine) or a multicast group"
        )
    return str(address)


def own_tag() -> str:
    """A tag for the frames one port sends, so that it knows its own echo."""
    return f"rodfeed-{uuid.uuid4().hex[:16]}"


def hear_own_group_only(bus: can.BusABC, group: str) -> None:
    """Set the bus's socket to receive its own group only, and read away what other
    groups' members sent in the moment before."""
    v6 = ipaddress.ip_address(group).version == 6
    family = socket.AF_INET6 if v6 else socket.AF_INET
    try:
        # fromfd duplicates the descriptor: closing the copy leaves the bus's socket open,
        # and an option set through it is the socket's.
        with socket.fromfd(bus.fileno(), family, socket.SOCK_DGRAM) as sock:
            if v6:
                sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
            else:
                sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
    except OSError as exc:  # a kernel before 4.20 (v6) or 2.6.31 (v4)
        log.warning("udp_multicast %s: other groups on the port will be heard: %s", group, exc)
        return
    for _ in range(_DRAIN_MAX):
        # A datagram that is not a frame (another program on the port) is read away too.
        with contextlib.suppress(can.CanOperationError):
            if bus.recv(timeout=0.0) is None:
                return
