"""Command-line entry points: rtcd (the daemon) and rtcctl (the client)."""

import argparse


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that takes options only by their full names: a tool that
    steers a running loop must not read ``--mod`` as whichever option it happens to
    start today (``--modes`` or a ``--mode`` added later)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
