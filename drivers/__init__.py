"""Drivers for the mount's drive electronics, behind one async ``Mount`` protocol.

:func:`open_mount` builds a driver from a URL (or a mapping with a ``url`` key and link
settings); the caller then ``await mount.connect()`` (or uses ``async with``):

==========================================  =============================================
URL                                         link
==========================================  =============================================
``modbus-tcp://HOST:PORT``                  Modbus TCP (default port 502)
``modbus-rtu:///dev/ttyUSB0?baudrate=N``    Modbus RTU on a serial port (default 115200)
``serial:///dev/ttyUSB0?baudrate=N``        the ASCII line protocol on a serial port
``serial-tcp://HOST:PORT``                  the ASCII line protocol over TCP
==========================================  =============================================

Query parameters, all optional: ``device_id`` (Modbus unit, default 1), ``baudrate``,
``exchange`` (``auto``, the default: one transaction per cycle where the device offers it;
``off``: separate read and write requests), and the
link settings of :class:`drivers.link.LinkPolicy` (``timeout_s``, ``retries``,
``backoff_initial_s``, ``backoff_max_s``, ``connect_timeout_s``).  A mapping may carry the same
keys next to ``url``.  A malformed URL raises :class:`~service.errors.ConfigError`.
"""

from __future__ import annotations

from urllib.parse import parse_qsl, urlsplit

from drivers.base import Mount
from drivers.link import LinkPolicy
from service.errors import ConfigError

SCHEMES = ("modbus-tcp", "modbus-rtu", "serial", "serial-tcp")
_POLICY_KEYS = {"timeout_s", "retries", "backoff_initial_s", "backoff_max_s", "connect_timeout_s"}


def open_mount(url_or_config: str | dict) -> Mount:
    """A (not yet connected) driver for a mount URL or configuration mapping."""
    if isinstance(url_or_config, dict):
        options = dict(url_or_config)
        url = options.pop("url", None)
        if not isinstance(url, str):
            raise ConfigError("a mount configuration needs a 'url' string, e.g. 'modbus-tcp://127.0.0.1:502'")
        options = {k: str(v) for k, v in options.items()}
    elif isinstance(url_or_config, str):
        url, options = url_or_config, {}
    else:
        raise ConfigError(f"a mount is given by a URL string or a mapping, not {type(url_or_config).__name__}")

    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in SCHEMES:
        raise ConfigError(f"mount URL {url!r}: unknown scheme {parts.scheme!r}; use one of "
                          + ", ".join(f"{s}://" for s in SCHEMES))
    query = dict(parse_qsl(parts.query, keep_blank_values=True))
    query.update(options)
    policy = LinkPolicy.from_mapping({k: query.pop(k) for k in list(query) if k in _POLICY_KEYS})
    baudrate = _int(query.pop("baudrate", "115200"), "baudrate", url)
    device_id = _int(query.pop("device_id", "1"), "device_id", url)
    exchange_text = query.pop("exchange", "auto").lower()
    if exchange_text not in ("auto", "off"):
        raise ConfigError(f"mount URL {url!r}: exchange must be 'auto' or 'off', got {exchange_text!r}")
    exchange = exchange_text == "auto"
    if query:
        raise ConfigError(f"mount URL {url!r}: unknown option(s) {sorted(query)}; known: "
                          f"{sorted(_POLICY_KEYS | {'baudrate', 'device_id', 'exchange'})}")

    if scheme in ("modbus-tcp", "serial-tcp"):
        host = parts.hostname
        try:
            port = parts.port
        except ValueError as exc:
            raise ConfigError(f"mount URL {url!r}: the port is not a number") from exc
        if not host:
            raise ConfigError(f"mount URL {url!r} needs a host, e.g. {scheme}://127.0.0.1:{502 if scheme == 'modbus-tcp' else 4001}")
        if scheme == "modbus-tcp":
            from drivers.modbus import ModbusMount
            return ModbusMount(host=host, port=port or 502, device_id=device_id, policy=policy, exchange=exchange)
        if port is None:
            raise ConfigError(f"mount URL {url!r} needs a port, e.g. serial-tcp://{host}:4001")
        from drivers.serial import SerialMount
        return SerialMount(host=host, tcp_port=port, policy=policy, exchange=exchange)

    path = parts.path
    if parts.netloc or not path.startswith("/"):
        raise ConfigError(f"mount URL {url!r}: give the device as an absolute path, e.g. {scheme}:///dev/ttyUSB0")
    if scheme == "modbus-rtu":
        from drivers.modbus import ModbusMount
        return ModbusMount(serial_port=path, baudrate=baudrate, device_id=device_id, policy=policy,
                           exchange=exchange)
    from drivers.serial import SerialMount
    return SerialMount(path, baudrate=baudrate, policy=policy, exchange=exchange)


def _int(text: str, name: str, url: str) -> int:
    try:
        value = int(text)
    except ValueError as exc:
        raise ConfigError(f"mount URL {url!r}: {name} must be a whole number, got {text!r}") from exc
    if value <= 0 and name == "baudrate" or not 0 <= value <= 255 and name == "device_id":
        raise ConfigError(f"mount URL {url!r}: {name} = {value} is out of range")
    return value
