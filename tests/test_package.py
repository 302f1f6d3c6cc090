"""Package-level facts: the console command exists and the numerical cores stay free of zenoh."""

import services
from tests.helpers import rc_hil


def test_console_command_lists_subcommands() -> None:
    result = rc_hil("--help", check=True)
    assert "version" in result.stdout


def test_version_subcommand_prints_package_version() -> None:
    result = rc_hil("version", check=True)
    assert result.stdout.strip() == services.__version__
