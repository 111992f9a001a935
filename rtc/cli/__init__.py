"""Command-line entry points: rtcd (the daemon) and rtcctl (the client)."""
