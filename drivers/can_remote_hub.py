"""The embedded hub's server: python-can-remote's ``python -m can_remote`` with ``FastWebSocket`` framing.

    python -m drivers.can_remote_hub --interface virtual --channel NAME -H 127.0.0.1 -p PORT

The same server, arguments and protocol as ``python -m can_remote`` (its HTTP handler already sets
TCP_NODELAY on every client socket: ``disable_nagle_algorithm``); only the WebSocket class its handler
builds per connection is ours (``drivers.fast_websocket``), which takes the per-byte Python loops out of
every frame the hub reads and fans out.
"""

from __future__ import annotations

import sys

import can_remote.server
from can_remote.__main__ import main

from drivers.fast_websocket import FastWebSocket


def run() -> None:
    can_remote.server.WebSocket = FastWebSocket   # the name the handler looks up for each new connection
    main()


if __name__ == "__main__":
    run()
    sys.exit(0)
