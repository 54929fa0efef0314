"""The one exception tree of signalfree.

Every error this project raises on purpose derives from :class:`SignalfreeError`, so a caller
(the CLI, a process main loop) can catch the root and print ``Type: message``::

    SignalfreeError
    ├── ConfigError (ValueError)        bad parameters, unknown keys, bad scenario or CLI input
    │   ├── UnknownKeyError             a configuration key the target does not define
    │   └── CredentialsError            a node's credentials or certificates missing or mismatched
    ├── MessageError (ValueError)       a bus message that does not decode or has the wrong schema
    ├── MeshError                       linked routers that did not reach each other in time
    └── LogError                        an MCAP log that cannot be used
        ├── NotALogError (ValueError)   not an MCAP file at all
        ├── SchemaVersionError          written by a newer schema than this software reads
        │                               (also a MessageError: a message of a newer schema)
        └── MissingTopicError (KeyError)

A truncated log is not an error: readers recover its complete part and say so. Nor is a failed
or infeasible MPC solve: ``LocalMpc.solve`` returns a fallback plan with its status
(``docs/models.md`` §7).
"""

from __future__ import annotations


class SignalfreeError(Exception):
    """Root of every error raised on purpose by signalfree."""


class ConfigError(SignalfreeError, ValueError):
    """A parameter, scenario, configuration key or command-line value is unusable."""


class UnknownKeyError(ConfigError):
    """A configuration mapping holds a key that the target does not define."""

    def __init__(self, where: str, unknown: list[str], known: list[str]) -> None:
        self.where = where
        self.unknown = sorted(unknown)
        self.known = sorted(known)
        super().__init__(
            f"unknown key(s) {', '.join(map(repr, self.unknown))} in {where}; "
            f"known keys: {', '.join(self.known)}"
        )


class CredentialsError(ConfigError):
    """A node's credentials or TLS files are missing, unreadable or do not match: built as
    ``<node>: <file>: <what is wrong>`` so the one line says who and which file."""

    def __init__(self, node: str, path: object, what: str) -> None:
        self.node = node
        self.path = str(path)
        super().__init__(f"{node}: {path}: {what}")


class MessageError(SignalfreeError, ValueError):
    """A bus message that cannot be used: it does not decode, or has the wrong schema."""


class MeshError(SignalfreeError):
    """The routers of a mesh (``run --routers N``) did not all reach each other in time."""


class LogError(SignalfreeError):
    """An MCAP log that cannot be used."""


class NotALogError(LogError, ValueError):
    """The file is not an MCAP file."""


class SchemaVersionError(LogError, MessageError):
    """The log (or message) was written with a schema version newer than this software reads."""


class MissingTopicError(LogError, KeyError):
    """A topic asked for is not in the log."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""
