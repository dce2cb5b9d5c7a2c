"""User-facing errors: one line that says what is wrong and how to fix it."""


def first_line(e: BaseException) -> str:
    """An exception's first line (at most 200 characters), for one-line errors."""
    text = str(e).strip().splitlines()
    return text[0][:200] if text else type(e).__name__


class UserError(Exception):
    """A problem with the user's input (data, flags, paths), reported as one line.

    Entry points catch it, print `error: <message>` and exit with status 2.
    """


class DataError(UserError):
    """A scene on disk is missing, malformed or inconsistent."""


class ConfigError(UserError):
    """A flag or flag combination is invalid."""


class TrainingDiverged(UserError):
    """Too many consecutive steps produced a NaN/Inf loss or gradient."""


class CheckpointError(UserError):
    """No checkpoint of a run can be read, or one does not fit the configured model."""


class RunDirError(UserError):
    """The run directory cannot be written (permissions, a full disk, a bad path)."""


class RunLocked(UserError):
    """Another live process is training into the same run directory."""
