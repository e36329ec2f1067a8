"""
Where a registration starts: the one reading of ``register(initial=...)``.

``initial`` is None (the configuration's ``outer.initial``), a keyword
("identity", "centroid", "global"), a SimilarityEstimate, or a 4x4 matrix
``[[s R, t], [0, 1]]`` as a numpy array or nested lists.  ``initial_kind``
says which of "identity", "centroid", "global" or "given" a spec is, and
``resolve_initial`` turns it into the starting SimilarityEstimate (the
global start registers features: registration/features.py).  A spec of
any other form is a RegistrationInputError naming it; nothing else in the
pipeline looks at the spec itself.  ``parse_initial`` is the one grammar
of a start written as text (``align --initial``, a manifest's ``initial``
cell).
"""

import json
from typing import Sequence, Union

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import (RegistrationError,
                                                  RegistrationInputError)
from lie_registration.registration.features import (global_start,
                                                    GlobalStartError)

KEYWORDS = ("identity", "centroid", "global")
InitialSpec = Union[None, str, SimilarityEstimate, np.ndarray,
                    Sequence[Sequence[float]]]


def initial_kind(initial: InitialSpec, cfg: RegistrationConfig) -> str:
    """Return "identity", "centroid", "global" or "given" (a transform)."""
    spec = cfg.outer.initial if initial is None else initial
    if isinstance(spec, str):
        if spec not in KEYWORDS:
            raise RegistrationInputError(
                f"initial must be {', '.join(KEYWORDS)}, a "
                f"SimilarityEstimate or a 4x4 matrix, got {spec!r}")
        return spec
    if isinstance(spec, SimilarityEstimate):
        return "given"
    try:
        shape = np.shape(spec)
    except ValueError:                  # ragged nested lists
        shape = None
    if shape != (4, 4):
        raise RegistrationInputError(
            f"initial must be {', '.join(KEYWORDS)}, a SimilarityEstimate "
            f"or a 4x4 matrix, got {type(spec).__name__} of shape {shape}")
    return "given"


def resolve_initial(initial: InitialSpec, source: Cloud, target: Cloud,
                    cfg: RegistrationConfig) -> SimilarityEstimate:
    """Turn identity / centroid / global / a transform into an estimate."""
    kind = initial_kind(initial, cfg)
    spec = cfg.outer.initial if initial is None else initial
    if kind == "identity":
        return SimilarityEstimate()
    if kind == "global":
        try:
            return global_start(source, target, cfg).estimate
        except GlobalStartError as err:
            raise RegistrationError(str(err)) from None
    if kind == "centroid":
        c, cp = source.points.mean(axis=0), target.points.mean(axis=0)
        a = np.sqrt(np.mean(np.sum((source.points - c) ** 2, axis=1)))
        b = np.sqrt(np.mean(np.sum((target.points - cp) ** 2, axis=1)))
        s = float(b / a) if a > 0 else 1.0
        if cfg.estimation.model != "similarity":
            s = 1.0
        return SimilarityEstimate(translation=cp - s * c, scale=s)
    if isinstance(spec, SimilarityEstimate):
        return spec
    try:
        return SimilarityEstimate.from_matrix(spec)
    except EstimationInputError as err:
        raise RegistrationInputError(f"initial transform: {err}") from None


def parse_initial(text: str) -> InitialSpec:
    """
    Return the start a text names (None for an empty one: the default).

    A keyword (identity, centroid, global), 16 numbers (a 4x4 matrix
    [[s R, t], [0, 1]] row by row), 7 numbers ``x y z qx qy qz qw`` (as
    node.sensor_to_base), separated by spaces or ``;``, or a JSON file with
    ``matrix`` or rotation/translation/scale (an ``align --json`` or batch
    result works).  Raises RegistrationInputError naming what is wrong.
    """
    from lie_registration.estimation import so3

    if not text:
        return None
    if text in KEYWORDS:
        return text
    parts = text.replace(";", " ").split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        return _transform_file(text)
    try:
        if not np.all(np.isfinite(values)):
            bad = dict.fromkeys(p for p, v in zip(parts, values)
                                if not np.isfinite(v))
            raise ValueError(f"{', '.join(repr(b) for b in bad)} is not a "
                             f"finite number")
        if len(values) == 16:
            return SimilarityEstimate.from_matrix(np.reshape(values, (4, 4)))
        if len(values) == 7:
            q = np.array(values[3:])
            norm = float(np.linalg.norm(q))
            if abs(norm - 1) >= 1e-3:
                raise ValueError(f"the quaternion {values[3:]} has norm "
                                 f"{norm:.6g}, not 1 (within 1e-3)")
            return SimilarityEstimate(rotation=so3.from_quaternion(q),
                                      translation=np.array(values[:3]))
    except ValueError as err:
        raise RegistrationInputError(f"initial {text!r}: {err}") from None
    raise RegistrationInputError(
        f"initial {text!r}: {len(values)} numbers; expected 16 (a 4x4 "
        f"matrix, row by row) or 7 (x y z qx qy qz qw)")


def _transform_file(path: str) -> SimilarityEstimate:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        if isinstance(data, list):
            return SimilarityEstimate.from_matrix(data)
        return SimilarityEstimate.from_dict(data)
    except OSError as err:
        raise RegistrationInputError(
            f"initial {path}: cannot read: {err.strerror}") from None
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        raise RegistrationInputError(
            f"initial {path}: not a transform (JSON with 'matrix' or "
            f"'rotation'/'translation'/'scale'): {err}") from None
