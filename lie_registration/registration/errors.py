"""The errors of register() and of its configuration."""

from lie_registration.errors import LieRegistrationError


class RegistrationError(LieRegistrationError, RuntimeError):
    """Registration could not produce an estimate; the message says why."""


class RegistrationInputError(LieRegistrationError, ValueError):
    """An argument of register() is malformed; the message names it."""


class ConfigError(LieRegistrationError, ValueError):
    """A configuration value is refused; the message names it and says why."""
