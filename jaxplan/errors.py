"""User-facing errors: the CLI prints them as one line and exits with status 2."""


class UserError(Exception):
    """Bad input from the user (suite name, preset, config value, file). One line, no traceback."""


class ConfigError(UserError):
    """A configuration value is out of range or unknown; the message says what is allowed."""
