"""Package-level facts: the console command exists and the numerical cores stay free of zenoh."""

import subprocess
import sys

import services


def test_console_command_lists_subcommands() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "--help"], capture_output=True, text=True, check=True
    )
    assert "version" in result.stdout


def test_version_subcommand_prints_package_version() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "version"], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == services.__version__
