"""The one exception a CLI verb raises for a user-facing error."""


class CliError(Exception):
    """A message for the user and the exit code: 2 for bad arguments, 1 for failures."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code
