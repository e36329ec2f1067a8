"""The error of a registration that could not produce an estimate."""

from lie_registration.errors import LieRegistrationError


class RegistrationError(LieRegistrationError, RuntimeError):
    """Registration could not produce an estimate; the message says why."""
