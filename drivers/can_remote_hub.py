"""The embedded hub's server: python-can-remote's server with ``FastWebSocket`` framing and a token.

    python -m drivers.can_remote_hub --interface virtual --channel NAME -H 127.0.0.1 -p PORT --token-file FILE

python-can-remote's ``RemoteServer`` (its HTTP handler already sets TCP_NODELAY on every client socket:
``disable_nagle_algorithm``), with two things of ours: the WebSocket class its handler builds per
connection (``drivers.fast_websocket``, which takes the per-byte Python loops out of every frame the hub
reads and fans out), and a request handler that lets in only requests for ``/<token>`` without an
``Origin`` header (as ``drivers.fast_hub`` does; the same refusal, logged with the client's uid). The
stock server's trace web page is not served.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

import can_remote.server
from can_remote.server import ClientRequestHandler, RemoteServer

from drivers.fast_hub import peer_uid, read_token, refusal
from drivers.fast_websocket import FastWebSocket

logger = logging.getLogger("maglev.hub")


class TokenRequestHandler(ClientRequestHandler):
    """python-can-remote's handler behind the hub's token (``token`` is set on the class by ``serve``)."""

    token = ""

    def _refused(self) -> bool:
        headers = {k.lower(): v for k, v in self.headers.items()}
        why = refusal(self.path, headers, self.token)
        if why is None:
            return False
        uid = peer_uid(self.client_address)
        logger.info("refused connection from %s:%d%s: %s", self.client_address[0], self.client_address[1],
                    f" (uid {uid})" if uid is not None else "", why)
        self.send_response(403)
        self.send_header("Content-Length", "0")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        return True

    def do_GET(self) -> None:      # (the names http.server dispatches to)
        if self._refused():
            return
        if self.headers.get("Upgrade", "").lower() == "websocket":
            self.start_websocket()
        else:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()

    def do_HEAD(self) -> None:
        if self._refused():
            return
        self.send_response(200)
        self.send_header("Content-Length", "0")
        self.end_headers()


def serve(host: str, port: int, token: str, **config: Any) -> None:
    can_remote.server.WebSocket = FastWebSocket   # the name the handler looks up for each new connection
    TokenRequestHandler.token = token
    server = RemoteServer(host, port, **config)
    server.RequestHandlerClass = TokenRequestHandler
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.can_remote_hub", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--channel", required=True, help="name of the server's bus")
    ap.add_argument("-i", "--interface", default="virtual", choices=["virtual"], help="always a virtual bus")
    ap.add_argument("-H", "--host", default="127.0.0.1")
    ap.add_argument("-p", "--port", type=int, required=True)
    ap.add_argument("--token-file", required=True, help="file holding the clients' token (mode 0600)")
    args = ap.parse_args(argv)
    logging.basicConfig(format="%(asctime)-15s %(message)s", level=logging.INFO)
    serve(args.host, args.port, read_token(args.token_file), channel=args.channel, bustype=args.interface)
    return 0


if __name__ == "__main__":
    sys.exit(main())
