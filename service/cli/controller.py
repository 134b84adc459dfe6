"""``xymount controller``: the command cycle's own process (``serve`` starts it for you).

    xymount controller --config FILE [--socket PATH] [--device-clock [--epoch-unix-s T]]

Owns the link to the drive, the pointing model, the limits, the state machine and the
trajectory, and serves them to the API process on a Unix socket (default
``<data_dir>/run/controller.sock``; docs/service.md).  Run it on its own (e.g. as a system
service with CAP_SYS_NICE and CAP_IPC_LOCK for ``cycle.realtime_priority`` and
``cycle.lock_memory``) and ``xymount serve`` with the same configuration attaches to it.
``--device-clock`` takes target time from the device's clock (the simulator), with the epoch
given or, by default, set by the first reading.  Prints ``controller: ready on PATH`` when it
serves; stops the mount and exits on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import logging


def register(subparsers) -> None:
    p = subparsers.add_parser("controller", help="run the command cycle in its own process (serve starts it)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", required=True, help="service configuration (JSON)")
    p.add_argument("--socket", metavar="PATH", help="the Unix socket to serve (default <data_dir>/run/controller.sock)")
    p.add_argument("--device-clock", action="store_true", help="target time from the device's clock (simulator)")
    p.add_argument("--epoch-unix-s", type=float, default=None, metavar="T",
                   help="with --device-clock: the UTC (Unix seconds) of device time 0 (default: from the first reading)")
    p.add_argument("--device-clock-speed", type=float, default=1.0, metavar="X",
                   help="with --device-clock: device seconds per real second (the simulator's --speed)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(handler=run)


def run(args) -> int:
    from service.config import load_config
    from service.control.process import default_socket_path
    from service.control.scheduling import keep_running_in_the_background
    from service.control.server import run_controller

    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s controller %(name)s: %(message)s")
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    keep_running_in_the_background()  # serve starts it in a process group of its own
    config = load_config(args.config)
    socket_path = args.socket or str(default_socket_path(config.data_dir))
    run_controller(config, socket_path, device_clock=args.device_clock, epoch_unix_s=args.epoch_unix_s,
                   speed=args.device_clock_speed)
    return 0
