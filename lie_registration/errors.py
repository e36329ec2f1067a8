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


class MissingExtraError(LieRegistrationError, ImportError):
    """A feature needs a dependency of an extra that is not installed."""


def require(module: str, extra: str, feature: str):
    """
    Return ``module`` imported, or raise MissingExtraError naming the extra.

    ``feature`` says what needs it (a command, an option); the message is
    one line: what is missing and the ``pip install`` that brings it.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(
            f"{feature} needs {module.split('.')[0]}, which is not "
            f"installed: pip install 'lie_registration[{extra}]'") from None
