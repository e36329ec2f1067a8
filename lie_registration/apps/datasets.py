"""
Published data typed in from the source papers (no files shipped).

``gps_istanbul``: N&K Table 1 and Sec. 7, five GPS stations of a landslide
area near Istanbul in October 1997 and March 1998 (from Acar et al. 2006),
with their covariance matrices (x 1e-8 m^2).  ``GPS_TABLE2`` is the
paper's Table 2 as printed.
"""

from typing import Dict, Tuple

import numpy as np

_OCT_1997 = [
    [4233187.8344, 2308228.6785, 4161469.1229],
    [4233190.6059, 2308518.3249, 4161336.2582],
    [4233429.1004, 2307875.2240, 4161292.4034],
    [4233259.8205, 2307712.3025, 4161553.4880],
    [4233770.4580, 2308340.5240, 4160740.3286],
]
_MAR_1998 = [
    [4233187.8612, 2308228.7042, 4161469.1383],
    [4233190.6124, 2308518.3166, 4161336.2682],
    [4233429.1008, 2307875.2239, 4161292.4029],
    [4233259.8309, 2307712.2990, 4161553.5007],
    [4233770.4534, 2308340.5219, 4160740.3181],
]
# Upper triangles (xx, xy, xz, yy, yz, zz) of the covariances, x 1e-8 m^2.
_COV_1997 = [
    (34, 10, 17, 12, 7, 33),
    (234, 83, 136, 97, 58, 245),
    (24, 8, 12, 10, 6, 25),
    (63, 25, 36, 28, 16, 53),
    (22, 8, 12, 9, 5, 23),
]
_COV_1998 = [
    (51, 18, 23, 18, 13, 30),
    (323, 140, 159, 148, 100, 218),
    (41, 14, 19, 16, 11, 28),
    (141, 47, 70, 49, 38, 96),
    (59, 20, 29, 24, 16, 43),
]

# N&K Table 2 as printed: t (m), s, axis l, angle (degrees), J.
GPS_TABLE2: Dict[str, Dict[str, object]] = {
    "Method 1": {
        "t": (-199.86035620, 42.52530293, 143.65787065), "s": 1.00000370,
        "l": (-0.04950650, 0.93285277, -0.35684003), "angle": 0.00224281,
        "J": 9.2429e-6},
    "Method 2": {
        "t": (-237.32542737, 85.27928886, 158.06078612), "s": 1.00000370,
        "l": (-0.03494625, 0.85967794, -0.50963968), "angle": 0.00267166,
        "J": 8.7283e-6},
    "Method 3": {
        "t": (-273.58000610, 99.29808570, 141.67312764), "s": 1.00000837,
        "l": (-0.01117288, 0.82289933, -0.56807733), "angle": 0.00288150,
        "J": 6.4095e-6},
}


def _sym(rows) -> np.ndarray:
    out = np.empty((len(rows), 3, 3))
    for k, (xx, xy, xz, yy, yz, zz) in enumerate(rows):
        out[k] = [[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]
    return out


def gps_istanbul() -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (points 1997, points 1998, covariances 1997, covariances 1998).

    Points in metres (ECEF).  Covariances are the printed integer matrices,
    the normalized covariances that reproduce the printed J values (times
    1e-8 they are absolute, m^2).
    """
    return (np.array(_OCT_1997), np.array(_MAR_1998), _sym(_COV_1997),
            _sym(_COV_1998))


def shared_data_dir() -> str:
    """
    Return the project's shared test-data directory (``../shared/data``).

    It lives beside the repository, not in it.  The environment variable
    ``LIE_REGISTRATION_SHARED_DATA``, when set, is the only place looked
    at; otherwise ``../shared/data`` from the repository root, then the
    same beside the repository this one was cloned from (a local ``git
    clone``, as CI makes).  Raises FileNotFoundError naming every place
    tried (tests skip with that reason: test/conftest.py).
    """
    import os
    import subprocess

    # lie_registration/apps/datasets.py -> the repository root
    root = os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))))
    tried = []
    env = os.environ.get("LIE_REGISTRATION_SHARED_DATA")
    if env:
        tried.append(env)
    else:
        tried.append(os.path.join(root, "..", "shared", "data"))
    try:
        origin = subprocess.run(
            ["git", "-C", root, "config", "--get", "remote.origin.url"],
            capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        origin = ""
    if origin and os.path.isdir(origin) and not env:
        tried.append(os.path.join(origin, "..", "shared", "data"))
    for path in tried:
        if os.path.isdir(path):
            return os.path.normpath(path)
    raise FileNotFoundError(
        "the shared test data (../shared/data) is not beside this checkout; "
        "tried " + ", ".join(os.path.normpath(p) for p in tried)
        + " (set LIE_REGISTRATION_SHARED_DATA)")
