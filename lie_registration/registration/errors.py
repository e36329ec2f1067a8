"""The error of a registration that could not produce an estimate."""


class RegistrationError(RuntimeError):
    """Registration could not produce an estimate; the message says why."""
