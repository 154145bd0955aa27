"""The zeroconf announcement: the dashboard and OctoPrint API as an
``_octoprint._tcp`` service by multicast DNS, as OctoPrint's discovery plugin
announces itself, so phone apps and Cura find the printer on the network
(python-zeroconf, the ``zeroconf`` extra; nothing when it is not installed).
Only an address other hosts reach is announced (``daemon.http_listen`` not
loopback)."""

from __future__ import annotations

import logging
import socket

from daemon.http import octoprint
from daemon.settings import is_loopback

log = logging.getLogger("slicerd.http")

SERVICE = "_octoprint._tcp.local."


def addresses(host: str) -> list[str]:
    """The IPv4 addresses ``host`` serves: itself, or every interface's but
    loopback for ``0.0.0.0``."""
    if host not in ("0.0.0.0", ""):
        return [host] if "." in host else []
    import ifaddr

    return [ip.ip for adapter in ifaddr.get_adapters() for ip in adapter.ips
            if isinstance(ip.ip, str) and not is_loopback(ip.ip)]


async def announce(host: str, port: int, uuid: str, name: str):
    """Register the service (an ``AsyncZeroconf`` to :func:`withdraw` later);
    None when there is nothing to announce or python-zeroconf is not installed."""
    if is_loopback(host):
        return None
    try:
        from zeroconf import IPVersion
        from zeroconf.asyncio import AsyncServiceInfo, AsyncZeroconf
    except ImportError:
        log.info("http: not announced by zeroconf (pip install 'slicerd[zeroconf]' for phone "
                 "apps and Cura to find it; daemon.http_zeroconf)")
        return None
    ips = addresses(host)
    if not ips:
        return None
    info = AsyncServiceInfo(
        SERVICE, f"{name}.{SERVICE}", port=port,
        addresses=[socket.inet_aton(ip) for ip in ips],
        properties={"path": "/", "version": octoprint.SERVER_VERSION,
                    "api": octoprint.API_VERSION, "uuid": uuid, "model": "slicerd"})
    zc = AsyncZeroconf(ip_version=IPVersion.V4Only)
    try:
        await zc.async_register_service(info)
    except Exception as exc:        # a network that takes no multicast: one line
        log.warning("http: zeroconf announcement failed: %s", exc)
        await zc.async_close()
        return None
    log.info("http: announced as %r (%s) on %s by zeroconf", name, SERVICE, ", ".join(ips))
    return zc


async def withdraw(zc) -> None:
    if zc is not None:
        await zc.async_unregister_all_services()
        await zc.async_close()
