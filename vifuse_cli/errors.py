"""The exception hierarchy and the exit codes the CLI maps them to.

Library code raises a :class:`VifuseError` subclass for anything the *user* can fix (bad
arguments, a broken recording, an invalid rig), with the file, key or record in the message.
Only ``vifuse_cli.cli`` turns them into an exit code and a one-line message. Any other exception
is a bug and exits 1 with a traceback.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_BAD_INPUT = 3
EXIT_INTERRUPTED = 130


class VifuseError(Exception):
    """Root of all user-facing errors. ``exit_code`` is what the CLI returns."""

    exit_code: int = EXIT_BAD_INPUT


class UsageError(VifuseError):
    """Bad command-line arguments or options (exit 2)."""

    exit_code = EXIT_USAGE


class OutputError(UsageError):
    """The output location cannot be written (exists as a file, read-only, disk full...)."""


class InputError(VifuseError):
    """Bad input data (exit 3)."""


class RigError(InputError):
    """The rig file or a calibration file it names is missing or invalid."""


class RecordingError(InputError):
    """A recording (MCAP, ASL folder, CSV) is unreadable or invalid."""


class MissingStreamError(RecordingError):
    """A topic, folder or column the rig names is not in the recording."""


class DatasetError(InputError):
    """A dataset folder written by an earlier stage is missing a table or is inconsistent."""


class LockError(VifuseError):
    """Another vifuse process holds the output folder's lock."""

    exit_code = 4
