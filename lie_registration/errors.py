"""
The one base of every error this package raises on purpose.

``except LieRegistrationError`` catches them all: bad input (the
``ValueError`` subclasses: a cloud, a file, a configuration value, a
manifest), an estimate that could not be made (``RegistrationError``) and
a command-line refusal.  Each specific class also keeps the builtin base
it had (``ValueError`` or ``RuntimeError``), so callers catching those
keep working.
"""


class LieRegistrationError(Exception):
    """Base of the package's own errors; the message says what is wrong."""
