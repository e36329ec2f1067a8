"""The errors of register(): a malformed argument, or no estimate."""

from lie_registration.errors import LieRegistrationError


class RegistrationError(LieRegistrationError, RuntimeError):
    """Registration could not produce an estimate; the message says why."""


class RegistrationInputError(LieRegistrationError, ValueError):
    """An argument of register() is malformed; the message names it."""
