"""The one exception of the protocol layer: a bad definition, naming file, key and value."""

from __future__ import annotations


class ProtocolError(ValueError):
    """A protocol, questionnaire or schedule problem: ``<file>: <table.key>: <message>``.

    Parameters
    ----------
    file
        Name of the file (or the record) the problem is in; empty when there is none.
    where
        Dotted TOML path of the bad table or key, e.g. ``toi[2].elevation`` (array indexes
        count from 0 in the file's order); empty for whole-file problems.
    message
        What is wrong, quoting the bad value, e.g. ``'XE' is not one of LE, HE``.
    """

    def __init__(self, file: str, where: str, message: str) -> None:
        self.file = file
        self.where = where
        self.message = message
        super().__init__(": ".join(part for part in (file, where, message) if part))
