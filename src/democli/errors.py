"""One exception family; the CLI turns each into a message and its exit code.

Exit codes (DESIGN §1): 0 ok, 1 findings in a report-only run, 2 usage or input error.
"""

from __future__ import annotations


class DemocliError(Exception):
    """Base of every error democli reports to a user instead of a traceback."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message if not self.hint else f"{self.message}\n  {self.hint}"


class UsageError(DemocliError):
    """The command line asks for something impossible (bad option value, missing folder)."""


class InputError(DemocliError):
    """The input data cannot be read as asked (unknown layout, unsupported format)."""


class ContractError(DemocliError):
    """A contract does not parse or breaks its schema; names the file, line and field."""

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        field: str | None = None,
        hint: str | None = None,
    ):
        where = path or "<contract>"
        if line is not None:
            where = f"{where}:{line}"
        full = f"{where}: {message}" if field is None else f"{where}: {field}: {message}"
        super().__init__(full, hint=hint)
        self.path = path
        self.line = line
        self.field = field


class OutputExistsError(DemocliError):
    """OUT exists and --force was not given."""


class LockedError(DemocliError):
    """Another live process holds the lock on OUT."""


class WriteError(DemocliError):
    """Writing the output failed (disk full, permission denied); nothing partial is left."""


JSON_LIMIT = 256 << 20  # a metadata JSON file democli reads whole is never this large


def read_json(path, *, message: str | None = None, hint: str | None = None, limit: int = JSON_LIMIT):
    """The parsed JSON file at path, read as a regular file (links followed) under a limit on the
    bytes actually read; a file that is missing, unreadable, special (a FIFO, a device), too
    large, not JSON or nested too deeply is an InputError, "MESSAGE: why" (by default "PATH is
    not readable JSON: why"), never a traceback and never a hang."""
    import json

    from democli.safepath import read_regular

    what = message or f"{path} is not readable JSON"
    try:
        return json.loads(read_regular(path, limit, follow_symlinks=True, what="JSON file").decode("utf-8"))
    except InputError as exc:
        raise InputError(f"{what}: {exc.message}", hint=hint or exc.hint) from None
    except RecursionError:
        raise InputError(f"{what}: JSON nested too deeply", hint=hint) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{what}: {exc}", hint=hint) from None
