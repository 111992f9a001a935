"""Exceptions raised by the models package."""


class ModelError(Exception):
    """A reconstructor file is unreadable, inconsistent or unusable.

    The message always names the file and what was wrong with it, so a loop
    that refuses a new reconstructor can log one line that says why.
    """
