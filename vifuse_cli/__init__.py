"""vifuse: closed-form visual-inertial estimation for recorded multi-drone flights.

Stages (one subpackage each): ``io`` (ingest), ``detect``, ``imu`` + ``window``, ``solvers``,
``evaluate``; ``simulate`` writes recordings in the formats users have. The CLI in
``vifuse_cli.cli`` is a thin layer over these library functions.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vifuse")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"

__all__ = ["__version__"]
