"""Running tests on a real SocketCAN vcan0: on the host, or inside User-Mode Linux (see harness.py)."""
