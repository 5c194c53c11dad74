"""Load on the app: concurrent websocket clients scrubbing and changing the model.

    python benchmarks/app_load.py [REC] [--clients 20] [--seconds 60]

REC defaults to the sample recording. Reports the server-side frame latency (request to
frame drawn, or to its being overtaken by a newer request) at p50 and p99, how many requests
were drawn, the model changes, clients dropped, and the server's memory before and after.
"""

from __future__ import annotations

import argparse
import socket

from app.load import run_load
from app.viewer import serve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    a = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server, app = serve(a.recording, port=port, block=False, log=lambda *args: None)
    try:
        report = run_load(app, port, clients=a.clients, seconds=a.seconds)
        print(report.summary())
    finally:
        server.stop()


if __name__ == "__main__":
    main()
