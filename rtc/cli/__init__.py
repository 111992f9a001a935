"""Command-line entry points: rtcd (the daemon) and rtcctl (the client)."""

import argparse
import difflib


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that takes options only by their full names: a tool that
    steers a running loop must not read ``--mod`` as whichever option it happens to
    start today (``--modes`` or a ``--mode`` added later).

    An option that no parser of the command knows is the first error reported, with
    the options it may have meant: argparse alone reported what followed from it (a
    required ``--config`` missing after ``--conf``, the value after ``--inst`` taken
    for the command)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        import sys
        argv = list(sys.argv[1:] if args is None else args)
        known = self._all_option_strings()
        for tok in argv:
            if tok == "--":
                break
            name = tok.split("=", 1)[0]
            if name.startswith("--") and len(name) > 2 and name not in known:
                near = sorted(o for o in known if o.startswith(name)) or \
                    difflib.get_close_matches(name, sorted(known), n=3, cutoff=0.7)
                hint = f" (did you mean {' or '.join(near)}?)" if near else ""
                self.error(f"unrecognized option {name}: options are taken by their full "
                           f"names{hint}")
        return super().parse_known_args(args, namespace)

    def _all_option_strings(self) -> set:
        """This parser's option strings and those of its subcommands, at any depth."""
        found = set()
        for action in self._actions:
            found.update(action.option_strings)
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    found |= (sub._all_option_strings() if isinstance(sub, Parser)
                              else {o for a in sub._actions for o in a.option_strings})
        return found
