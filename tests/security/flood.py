"""A flood of idle connections from its own process.

`python -m tests.security.flood HOST PORT N [GREETING_HEX]` opens N connections to HOST:PORT,
says so ({"event": "full"}), then holds them (re-opening each one the server closes) until its
stdin closes, and prints one JSON line: connections opened, dropped by the server, most held.
"""

from __future__ import annotations

import json
import sys
import threading

from tests.security.conftest import Flood, raise_own_fd_limit


def main(argv: list[str]) -> int:
    """Run the flood until stdin closes."""
    host, port, n = argv[0], int(argv[1]), int(argv[2])
    greeting = bytes.fromhex(argv[3]) if len(argv) > 3 else b""
    raise_own_fd_limit(n + 256)
    flood = Flood((host, port), n, greeting=greeting)
    stop = threading.Event()
    flood.fill()   # all of them once, then held (re-opened) from a thread
    sys.stdout.write(json.dumps({"event": "full", "held": len(flood.socks)}) + "\n")
    sys.stdout.flush()
    worker = threading.Thread(target=flood.run, args=(stop,), daemon=True)
    worker.start()
    sys.stdin.read()          # until the test closes our stdin
    stop.set()
    worker.join(30.0)
    held = len(flood.socks)
    flood.close()
    sys.stdout.write(json.dumps({"opened": flood.opened, "dropped": flood.dropped,
                                 "held": held, "peak_held": flood.peak}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
