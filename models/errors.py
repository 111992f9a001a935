"""Exceptions raised by the models package."""


class ModelError(Exception):
    """A reconstructor file is unreadable, inconsistent or unusable.

    The message always names the file and what was wrong with it, so a loop
    that refuses a new reconstructor can log one line that says why.
    """


INPUT_ERRORS = (ModelError, ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
                NotADirectoryError, PermissionError)
"""What a model tool's bad input (files, data, arguments) raises."""


def run_cli(main, prog: str, argv=None) -> int:
    """Run a model tool's ``main(argv)``; bad input ends in one line naming what was
    wrong and exit status 2, not a traceback."""
    import sys
    try:
        return main(argv)
    except INPUT_ERRORS as exc:
        text = str(exc)
        if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in text:
            text = f"{exc.filename}: {text}"
        print(f"{prog}: {text}", file=sys.stderr)
        return 2


def check_out_file(path: str, *sources: str) -> None:
    """Refuse an output file path before any work: a directory, a missing folder, or
    one of the input files (ValueError naming it)."""
    import os
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory; name the output file")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ValueError(f"{path}: the folder {parent} does not exist")
    for src in sources:   # the real files: a link or another spelling is the same one
        if src and os.path.realpath(src) == os.path.realpath(path):
            raise ValueError(f"{path} is also the input file {src}; write to another file")
