"""Errors that the CLI turns into a one-line message and exit code 2."""

from __future__ import annotations


class InputError(Exception):
    """Bad user input: names the file, the field (a JSON path or option) and the reason."""

    def __init__(self, file: str, field: str, reason: str):
        self.file, self.field, self.reason = str(file), field, reason
        super().__init__(f"{self.file}: {field}: {reason}" if field else f"{self.file}: {reason}")


class ManifestError(InputError):
    """A manifest that does not satisfy the `sfm-pseudo/manifest@1` contract."""


class CacheError(InputError):
    """A cache file of another format, version or layout than the one expected."""
