"""The project's error types. Every error a user can cause derives from BiactError, which the CLI prints as
one clear line instead of a traceback."""

from __future__ import annotations


class BiactError(Exception):
    """An error with a message meant for the person running the command."""


class ConfigError(BiactError, ValueError):
    """A configuration value is wrong. Names the file, the field and what is allowed."""

    def __init__(self, file: str, field: str, problem: str, allowed: str | None = None) -> None:
        self.file, self.field, self.problem, self.allowed = file, field, problem, allowed
        text = f"{file}: field '{field}': {problem}"
        if allowed:
            text += f" (allowed: {allowed})"
        super().__init__(text)


class MessageError(BiactError, ValueError):
    """A message failed strict decoding or validation. Names the offending field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field, self.problem = field, problem
        super().__init__(f"{field}: {problem}")
