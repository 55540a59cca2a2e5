"""The bus layer: open a configured CAN bus as a python-can ``BusABC``.

:func:`open_bus` picks the backend named by ``[bus.NAME].backend``:

``socketcan``
    python-can's SocketCAN on ``interface`` (vcan0, can0), with a larger receive buffer.
``rigbus``
    the embedded bus (:mod:`rig.bus.rigbus`): a broker per bus on a Unix socket in the rig's
    private run directory, channel ``"RIG/BUS"``.
``udp_multicast``
    python-can's UDP multicast, only with a group in ``ff11::/16`` (interface-local) and
    ``hop_limit = 0``; any other group, IPv4, or another hop limit would send packets off this
    host and is refused.
``virtual``
    python-can's in-process virtual bus, channel ``"RIG/BUS"`` (unit tests).
``auto``
    ``socketcan`` when ``interface`` exists on this machine (``/sys/class/net/IFACE``), else
    ``rigbus``.

Statistics of an embedded bus (:func:`rigbus_control` with ``{"op": "stats"}``, or
``bus-BUS.stats.json`` in the run directory, rewritten every second) have these keys:
``rig, bus, pid, running, t, started, uptime_s, bitrate, data_bitrate, bit_timing, frames``
(transmitted on the bus), ``frames_in`` (received from clients), ``bytes`` (payload),
``bits``, ``busy_s`` (time the bus was occupied), ``bus_load_pct`` (over the last
``load_window_s``, default 1 s), ``bus_load_avg_pct`` (since start), ``per_id``
(``{"0x123": n, "0x18DAF110": n}``: 3 hex digits standard, 8 extended), ``errors``
(``error_frames, injected_error_frames, corrupted, dropped, bad_records, bus_off_dropped``), ``clients``, ``clients_total``, ``disconnects``
(``closed, stalled, refused``), ``backpressure`` (``events, held_s, active``),
``pending_frames`` and ``faults`` (``drop_pct, corrupt_pct, delay_ms, seed``).
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
from typing import TYPE_CHECKING, Any

from rig import paths
from rig.bus.control import bus_paths, read_stats_file, rigbus_control
from rig.errors import BusError

if TYPE_CHECKING:  # pragma: no cover
    import can

    from rig.config import BusConfig, RigConfig

__all__ = ["open_bus", "interface_exists", "rigbus_control", "read_stats_file", "bus_paths", "check_udp_group",
           "SOCKETCAN_RCVBUF_BYTES", "UDP_GROUP_NET"]

#: Receive buffer asked for SocketCAN sockets (the kernel may cap it at net.core.rmem_max).
SOCKETCAN_RCVBUF_BYTES = 4 << 20
#: The only multicast groups udp_multicast may use: interface-local scope.
UDP_GROUP_NET = ipaddress.ip_network("ff11::/16")
_IFACE_RE = re.compile(r"^[^/\0\s]{1,15}$")


def interface_exists(name: str) -> bool:
    """Whether the network interface ``name`` (vcan0, can0) exists on this machine.

    >>> interface_exists("no-such-if0")
    False
    """
    if not name or not _IFACE_RE.match(name) or name in (".", ".."):
        return False
    return os.path.exists(f"/sys/class/net/{name}")


def check_udp_group(bus: str, group: str, hop_limit: int) -> None:
    """Refuse a udp_multicast setting that could send packets off this host (BusError)."""
    if not group:
        raise BusError(f"bus {bus}: udp_multicast needs a group in ff11::/16 (interface-local), got none")
    try:
        addr = ipaddress.ip_address(group)
    except ValueError:
        raise BusError(f"bus {bus}: udp_multicast group {group!r}: expected an IPv6 address in ff11::/16") from None
    if addr.version == 4:
        raise BusError(
            f"bus {bus}: udp_multicast group {group}: IPv4 is refused (it would send packets off this host); "
            "expected an IPv6 group in ff11::/16")
    if addr not in UDP_GROUP_NET:
        raise BusError(
            f"bus {bus}: udp_multicast group {group}: expected a group in ff11::/16 (interface-local scope), "
            "anything else can leave this host")
    if hop_limit != 0:
        raise BusError(f"bus {bus}: udp_multicast group {group}: hop_limit must be 0, got {hop_limit}")


def _resolve(name: str, config) -> tuple[BusConfig, str, str]:
    from rig.config import BusConfig, RigConfig

    if isinstance(config, RigConfig):
        buses = config.bus
        if name not in buses:
            known = ", ".join(buses) or "none"
            raise BusError(f"bus {name!r}: not in {config.path} (known buses: {known})")
        rig_cfg = getattr(config, "rig", None)
        return buses[name], getattr(rig_cfg, "name", "") or "", getattr(rig_cfg, "run_root", "") or ""
    if isinstance(config, BusConfig):
        return config, "", ""
    raise BusError(f"bus {name!r}: expected a RigConfig or a BusConfig, got {type(config).__name__}")


def open_bus(name: str, config: RigConfig | BusConfig, *, rig: str | None = None, receive_own_messages: bool = False,
             can_filters=None, **kw: Any) -> can.BusABC:
    """Open bus ``name`` of the configuration as a python-can bus.

    Parameters
    ----------
    name : str
        Bus name (``dcs``, ``harness``): the ``[bus.NAME]`` section.
    config : RigConfig or BusConfig
        The loaded configuration, or one bus's section.
    rig : str, optional
        Rig name for the embedded and virtual buses; default ``$RIG_NAME``, else ``[rig].name``,
        else ``"default"``.
    receive_own_messages : bool
        python-can's rule: also receive the frames this bus object sends.
    can_filters : list of dict, optional
        python-can acceptance filters.
    **kw
        Passed to the backend (for rigbus e.g. ``client_name``, ``receive``; see
        :class:`rig.bus.rigbus.RigBus`).

    Returns
    -------
    can.BusABC
        Close it with ``shutdown()`` (or use it as a context manager).

    Raises
    ------
    BusError
        One line naming the bus, when the backend cannot be opened or is refused.
    """
    bc, cfg_rig, run_root = _resolve(name, config)
    bus = bc.name or name
    rig_name = paths.rig_name(rig or os.environ.get("RIG_NAME") or cfg_rig or None)
    backend = bc.backend
    if backend == "auto":
        backend = "socketcan" if interface_exists(bc.interface) else "rigbus"
    try:
        import can
    except ImportError as exc:  # pragma: no cover - python-can is a dependency
        raise BusError(f"bus {bus}: python-can is not installed: {exc}") from None
    common = dict(receive_own_messages=receive_own_messages, can_filters=can_filters)
    try:
        if backend == "socketcan":
            if not bc.interface:
                raise BusError(f"bus {bus}: backend socketcan needs an interface (vcan0, can0), got none")
            if not interface_exists(bc.interface):
                raise BusError(f"bus {bus}: SocketCAN interface {bc.interface} does not exist on this machine")
            b = can.Bus(interface="socketcan", channel=bc.interface, fd=bc.fd, **common, **kw)
            _grow_rcvbuf(b)
            return b
        if backend == "rigbus":
            from rig.bus.rigbus import RigBus

            return RigBus(channel=f"{rig_name}/{bus}", bitrate=bc.bitrate, data_bitrate=bc.data_bitrate,
                          bit_timing=bc.bit_timing, fd=bc.fd, run_root=run_root, **common, **kw)
        if backend == "udp_multicast":
            hop = kw.pop("hop_limit", bc.hop_limit)
            group = kw.pop("channel", bc.group)
            check_udp_group(bus, group, hop)
            if receive_own_messages:
                raise BusError(f"bus {bus}: udp_multicast cannot receive its own messages (python-can refuses it)")
            try:
                import msgpack  # noqa: F401 - python-can's udp_multicast needs it
            except ImportError:
                raise BusError(f"bus {bus}: udp_multicast needs the msgpack package (pip install msgpack)") from None
            return can.Bus(interface="udp_multicast", channel=group, port=bc.port, hop_limit=0, fd=bc.fd,
                           can_filters=can_filters, **kw)
        if backend == "virtual":
            return can.Bus(interface="virtual", channel=f"{rig_name}/{bus}", **common, **kw)
    except BusError:
        raise
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        msg = str(exc).replace("\n", " ")
        raise BusError(f"bus {bus}: cannot open backend {backend}: {msg}") from None
    raise BusError(f"bus {bus}: unknown backend {backend!r}")


def _grow_rcvbuf(b) -> None:
    """Ask for a larger receive buffer on a SocketCAN socket (best effort)."""
    sock = getattr(b, "socket", None)
    if sock is None:
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, SOCKETCAN_RCVBUF_BYTES)
            return
        except OSError:
            continue
