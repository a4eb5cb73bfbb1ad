"""A Zenoh router for a lab network, with the bench's authentication and access control: ``python -m bench.router``.

    python -m bench.router --listen tls/10.0.0.5:7447 --config lab.toml [--set KEY=VALUE ...]

The bench joins it with ``telemetry.connect = "tls/10.0.0.5:7447"``; tools on other machines connect to it
(``maglev-bench cmd|watch --endpoint tls/10.0.0.5:7447``). It runs the same configuration as the bench (the
``[telemetry]`` table: ``bench_id``, ``auth_user``, ``auth_dictionary_file``, ``acl_readonly_users``, and for
a ``tls/`` endpoint ``tls_cert_file`` and ``tls_key_file``), so it refuses the same users and gives each the
same rights (:func:`bench.telemetry.access_control`): the bench's user (the bench's uplink) anything under
``maglev/<bench-id>/``, operators their own command keys, read-only users status, schema and telemetry. A
router that listens beyond loopback must authenticate. It runs until SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bench.config import ConfigError, load_config
from bench.stop_signal import StopSignal, stop_on
from bench.telemetry import LOOPBACK_HOSTS, Telemetry, TelemetryError, authenticates

EXIT_OK, EXIT_USAGE = 0, 2


def check_listen(listen: str, authenticated: bool) -> str | None:
    """Why ``listen`` cannot be a router's endpoint (None: it can)."""
    proto, _, address = listen.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return f"--listen {listen!r}: expected tcp/HOST:PORT or tls/HOST:PORT"
    if host.strip("[]") not in LOOPBACK_HOSTS and not authenticated:
        return (f"--listen {listen!r} without authentication: anyone on that network could command the bench; "
                f"set telemetry.auth_user, auth_password_file and auth_dictionary_file (or listen on loopback)")
    return None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.router", description=__doc__.splitlines()[0])
    ap.add_argument("--listen", required=True, help="the router's endpoint, tcp/HOST:PORT or tls/HOST:PORT")
    ap.add_argument("--config", help="TOML file with the bench's [telemetry] table")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one configuration value (repeatable)")
    args = ap.parse_args(argv)
    try:
        tcfg = load_config(args.config, args.overrides).telemetry
    except ConfigError as exc:
        print(f"bench.router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    why = check_listen(args.listen, authenticates(tcfg))
    if why is not None:
        print(f"bench.router: {why}", file=sys.stderr)
        return EXIT_USAGE
    stop = StopSignal()
    stop_on(stop)
    try:
        router = Telemetry(tcfg, "router", args.listen, "router", announce=False)
    except TelemetryError as exc:
        print(f"bench.router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with router:
        auth = "authentication and access control on" if authenticates(tcfg) else "no authentication"
        print(f"router listening on {args.listen} for bench {tcfg.bench_id!r} ({auth})", flush=True)
        try:
            while not stop.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
    print("router stopped", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
