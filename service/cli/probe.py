"""``xymount probe``: read a mount's information, encoders and status once, through the real driver.

    xymount probe --modbus-tcp HOST:PORT | --modbus-rtu PATH | --serial PATH |
                  --serial-tcp HOST:PORT | --url URL  [--json] [--timeout S]

It only reads (it never arms the device's watchdog).  When nothing answers it fails with one
line on standard error and a non-zero exit status within about ``--timeout`` seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math

from service.errors import ConfigError, LinkDownError, LinkError, LinkTimeoutError


def register(subparsers) -> None:
    p = subparsers.add_parser("probe", help="read a mount's encoders and status once",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--modbus-tcp", metavar="HOST:PORT")
    where.add_argument("--modbus-rtu", metavar="PATH")
    where.add_argument("--serial", metavar="PATH")
    where.add_argument("--serial-tcp", metavar="HOST:PORT")
    where.add_argument("--url", help="a mount URL, e.g. modbus-tcp://127.0.0.1:502 (see docs/protocol.md)")
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--timeout", type=float, default=3.0, help="give up after this many seconds (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def url_from_args(args) -> str:
    if args.url:
        return args.url
    if args.modbus_tcp:
        return f"modbus-tcp://{args.modbus_tcp}"
    if args.serial_tcp:
        return f"serial-tcp://{args.serial_tcp}"
    if args.modbus_rtu:
        return f"modbus-rtu://{args.modbus_rtu}?baudrate={args.baudrate}"
    return f"serial://{args.serial}?baudrate={args.baudrate}"


def run(args) -> int:
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    # pymodbus logs every failed attempt; the probe reports the outcome in one line instead.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    result = asyncio.run(probe(url_from_args(args), args.timeout))
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        info, enc, st = result["info"], result["encoders"], result["status"]
        print(f"device     {info['vendor']} {info['model']} firmware {info['firmware']} "
              f"(protocol {info['protocol_version']}), {result['url']}")
        print(f"offers     {', '.join(info['capabilities']) or 'nothing beyond the basic commands'}")
        print(f"encoders   L = {enc['l_deg']:+.6f} deg   B = {enc['b_deg']:+.6f} deg"
              if enc is not None else f"encoders   not valid: {result['encoder_error']}")
        print(f"status     {', '.join(st['flags']) or 'none'}; fault {st['fault']}")
        print(f"clock      device time {st['device_time_s']:.3f} s, watchdog {st['heartbeat_timeout_s']:g} s")
    return 0


def capability_names(bits: int) -> list[str]:
    """The device's capability bits in words (docs/protocol.md, register 7 / INFO)."""
    from drivers.base import CAPABILITY_CAMERA, CAPABILITY_EXCHANGE

    names = [name for bit, name in ((CAPABILITY_CAMERA, "star camera"),
                                    (CAPABILITY_EXCHANGE, "one-transaction cycle")) if bits & bit]
    unknown = bits & ~(CAPABILITY_CAMERA | CAPABILITY_EXCHANGE)
    return names + ([f"unknown bits 0x{unknown:04X}"] if unknown else [])


async def probe(url: str, timeout_s: float) -> dict:
    """Connect, read once, close; raises a LinkError subclass when the device does not answer."""
    from drivers import open_mount
    from drivers.link import LinkPolicy

    per_try = max(0.05, min(0.5, timeout_s / 4))
    policy = LinkPolicy(timeout_s=per_try, retries=1, backoff_initial_s=0.05,
                        connect_timeout_s=max(0.1, timeout_s / 3))
    base_url, sep, query = url.partition("?")
    settings = "&".join(f"{k}={v}" for k, v in (("timeout_s", policy.timeout_s), ("retries", policy.retries),
                                                 ("backoff_initial_s", policy.backoff_initial_s),
                                                 ("connect_timeout_s", policy.connect_timeout_s)))
    mount = open_mount(f"{base_url}?{query + '&' if query else ''}{settings}")

    async def read_all() -> dict:
        await mount.connect()
        info = await mount.info()
        status = await mount.read_status()
        try:
            reading = await mount.read_encoders()
            encoders, encoder_error = {"l_deg": reading.l_deg, "b_deg": reading.b_deg,
                                       "device_time_s": reading.device_time_s}, None
        except LinkError as exc:  # a stuck encoder is reported, not a probe failure
            if isinstance(exc, (LinkDownError, LinkTimeoutError)):
                raise
            encoders, encoder_error = None, str(exc)
        return {
            "url": base_url,
            "info": {"vendor": info.vendor, "model": info.model, "firmware": info.firmware,
                     "protocol_version": info.protocol_version,
                     "counts_per_rev_l": info.counts_per_rev_l, "counts_per_rev_b": info.counts_per_rev_b,
                     "capabilities": capability_names(mount.capabilities)},
            "encoders": encoders,
            "encoder_error": encoder_error,
            "status": {"flags": [f.name for f in type(status.status) if f and f in status.status],
                       "status_word": int(status.status), "fault": status.fault.name,
                       "device_time_s": status.device_time_s,
                       "heartbeat_timeout_s": status.heartbeat_timeout_s},
        }

    try:
        return await asyncio.wait_for(read_all(), timeout_s)
    except asyncio.TimeoutError as exc:
        raise LinkTimeoutError(f"no answer from {base_url} within {timeout_s:g} s") from exc
    finally:
        await mount.close()
