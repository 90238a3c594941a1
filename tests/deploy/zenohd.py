"""A stand-in for ``zenohd -c FILE`` where no zenohd binary is installed: a Python Zenoh session in
router mode opened from the very JSON5 file (zenoh's own config parser, the same TLS, mTLS and access
control code as zenohd; the REST and storage plugins are what it lacks, and the deployment uses
neither). It runs until SIGTERM or SIGINT, as zenohd does, and logs like our other processes.

    python -m tests.deploy.zenohd -c deploy/zenoh/gpu-router.json5
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import zenoh


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenohd (Python stand-in)")
    parser.add_argument("-c", "--config", required=True, help="zenohd's JSON5 config file")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s zenohd: %(message)s")
    log = logging.getLogger("zenohd")
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    try:
        config = zenoh.Config.from_file(args.config)
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        log.error("cannot start the router from %s: %s", args.config, exc)
        return 1
    log.info("router %s up from %s", session.zid(), args.config)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
