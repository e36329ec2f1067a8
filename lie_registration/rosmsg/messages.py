"""
SimilarityEstimate -> ROS messages (and back), for rclpy and rosbags alike.

Conventions (docs/architecture.md): outputs carry the *source* cloud's stamp, the
*target* frame as parent (header.frame_id) and the source frame as child.

* ``TransformStamped``: R and t (the similarity's rotation and translation;
  the scale goes separately, tf has none).
* ``PoseWithCovarianceStamped``: R, t and the 6x6 covariance in ROS order
  (x, y, z, rot x, rot y, rot z), row-major, m^2 and rad^2.  The rotation
  part is the estimator's left (fixed-axis, parent-frame) perturbation w,
  which is what ROS's "fixed-axis representation" asks for; the 7x7
  (w, t, s) covariance is reordered to (t, w) and s is marginalized out.
* ``Vector3Stamped``: (s, s, s).
* ``nav_msgs/Odometry`` (sequential mode): the pose (R, t) with the same
  6x6 covariance, and a twist from the last step, in the child frame.
* ``nav_msgs/Path`` (mapping): poses at their own stamps.
* ``DiagnosticArray``: one DiagnosticStatus with key/value pairs.

Nothing here imports rclpy: message classes are passed in (``types``),
and lie_registration.rosmsg.msgtypes builds members of either flavour.
"""

from dataclasses import dataclass
from typing import Any, Dict

import numpy as np

from lie_registration.estimation import so3
from lie_registration.rosmsg.msgtypes import build, is_rclpy_class, time_values
from lie_registration.estimation.estimate import SimilarityEstimate

# (x, y, z, rot x, rot y, rot z) from the estimator's (w1, w2, w3, t, s).
ROS_ORDER = np.array([3, 4, 5, 0, 1, 2])

OK, WARN, ERROR, STALE = 0, 1, 2, 3


@dataclass
class MessageTypes:
    """The message classes the conversions build (one flavour)."""

    TransformStamped: Any
    PoseWithCovarianceStamped: Any
    Vector3Stamped: Any
    DiagnosticArray: Any
    PointCloud2: Any
    typestore: Any = None
    Odometry: Any = None
    Path: Any = None


def rclpy_types() -> MessageTypes:
    """Return the rclpy message classes (imports the message packages)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import (PoseWithCovarianceStamped,
                                   TransformStamped, Vector3Stamped)
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import PointCloud2

    return MessageTypes(TransformStamped, PoseWithCovarianceStamped,
                        Vector3Stamped, DiagnosticArray, PointCloud2,
                        Odometry=Odometry, Path=Path)


def rosbags_types(typestore) -> MessageTypes:
    """Return the classes of a rosbags typestore."""
    t = typestore.types
    return MessageTypes(t["geometry_msgs/msg/TransformStamped"],
                        t["geometry_msgs/msg/PoseWithCovarianceStamped"],
                        t["geometry_msgs/msg/Vector3Stamped"],
                        t["diagnostic_msgs/msg/DiagnosticArray"],
                        t["sensor_msgs/msg/PointCloud2"], typestore,
                        Odometry=t["nav_msgs/msg/Odometry"],
                        Path=t["nav_msgs/msg/Path"])


def _header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": time_values(stamp_ns), "frame_id": frame_id}


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(r) -> dict:
    x, y, z, w = so3.to_quaternion(r)
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def pose_covariance(estimate: SimilarityEstimate) -> np.ndarray:
    """Return the 6x6 pose covariance in ROS order (x y z rx ry rz)."""
    return estimate.covariance[np.ix_(ROS_ORDER, ROS_ORDER)]


def transform_stamped(types: MessageTypes, estimate: SimilarityEstimate,
                      stamp_ns: int, parent: str, child: str):
    """Return geometry_msgs/TransformStamped parent <- child (R, t)."""
    values = {"header": _header(stamp_ns, parent), "child_frame_id": child,
              "transform": {"translation": _vec(estimate.translation),
                            "rotation": _quat(estimate.rotation)}}
    return build(types.TransformStamped, values, types.typestore)


def pose_with_covariance(types: MessageTypes, estimate: SimilarityEstimate,
                         stamp_ns: int, parent: str):
    """Return geometry_msgs/PoseWithCovarianceStamped with the 6x6 covariance."""
    cov = pose_covariance(estimate).reshape(36).astype(np.float64)
    return build(types.PoseWithCovarianceStamped, {
        "header": _header(stamp_ns, parent),
        "pose": {"pose": {"position": _vec(estimate.translation),
                          "orientation": _quat(estimate.rotation)},
                 "covariance": cov}}, types.typestore)


def twist_of_step(step: SimilarityEstimate, dt_s: float):
    """
    Return (linear, angular, 6x6 covariance) of one step over ``dt_s``.

    ``step`` is the motion ``previous <- current`` of the child frame: the
    linear velocity in the current child frame is ``R^T t / dt``, the
    angular one ``log(R) / dt`` (the same axis in both frames); the
    covariance is the step's, mapped likewise and divided by dt^2, in ROS
    order (vx vy vz wx wy wz).
    """
    r = step.rotation
    g = np.zeros((6, 7))
    g[0:3, 3:6] = r.T
    g[3:6, 0:3] = np.eye(3)
    cov = g @ step.covariance @ g.T / dt_s ** 2
    return (r.T @ step.translation / dt_s, so3.log(r) / dt_s, cov)


def odometry(types: MessageTypes, pose: SimilarityEstimate, stamp_ns: int,
             parent: str, child: str, step: SimilarityEstimate = None,
             dt_s: float = 0.0):
    """Return nav_msgs/Odometry parent <- child, with a twist from ``step``."""
    linear = angular = np.zeros(3)
    twist_cov = np.zeros(36)
    if step is not None and dt_s > 0:
        linear, angular, cov = twist_of_step(step, dt_s)
        twist_cov = cov.reshape(36)
    values = {
        "header": _header(stamp_ns, parent), "child_frame_id": child,
        "pose": {"pose": {"position": _vec(pose.translation),
                          "orientation": _quat(pose.rotation)},
                 "covariance": pose_covariance(pose).reshape(36).astype(
                     np.float64)},
        "twist": {"twist": {"linear": _vec(linear), "angular": _vec(angular)},
                  "covariance": np.asarray(twist_cov, dtype=np.float64)}}
    return build(types.Odometry, values, types.typestore)


def path(types: MessageTypes, poses, stamps_ns, stamp_ns: int, parent: str):
    """Return nav_msgs/Path of poses (parent <- each) at their stamps."""
    return build(types.Path, {
        "header": _header(stamp_ns, parent),
        "poses": [{"header": _header(t, parent),
                   "pose": {"position": _vec(p.translation),
                            "orientation": _quat(p.rotation)}}
                  for p, t in zip(poses, stamps_ns)]}, types.typestore)


def scale_stamped(types: MessageTypes, estimate: SimilarityEstimate,
                  stamp_ns: int, parent: str):
    """Return geometry_msgs/Vector3Stamped (s, s, s)."""
    s = float(estimate.scale)
    return build(types.Vector3Stamped, {
        "header": _header(stamp_ns, parent), "vector": _vec((s, s, s))},
        types.typestore)


def estimate_values(result) -> Dict[str, str]:
    """Return the diagnostic key/values of a RegistrationResult."""
    est = result.estimate
    sd = est.standard_deviations
    return {
        "cost_J": f"{est.cost:.6g}", "sigma_hat": f"{est.noise_level:.4g}",
        "scale": f"{est.scale:.9f}", "scale_sd": f"{sd[6]:.3g}",
        "rotation_sd_rad": f"{np.linalg.norm(sd[:3]):.3g}",
        "translation_sd_m": f"{np.linalg.norm(sd[3:6]):.3g}",
        "inliers": str(result.num_inliers),
        "inlier_ratio": f"{result.inlier_ratio:.3f}",
        "outer_iterations": str(result.outer_iterations),
        "lm_iterations": str(est.iterations),
        "converged": str(bool(result.converged)),
        "stop_reason": result.stop_reason,
        "degenerate": est.degeneracy or "no",
        "registration_ms": f"{1e3 * result.timing['total']:.1f}",
        "status": result.status,
        "reasons": "; ".join(result.reasons) or "none",
    }


# Diagnostic level of each verdict (RegistrationResult.status).
VERDICT_LEVEL = {"ok": 0, "suspect": 1, "failed": 2}


def diagnostic_array(types: MessageTypes, stamp_ns: int, name: str,
                     level: int, message: str, values: Dict[str, str],
                     hardware_id: str = ""):
    """Return diagnostic_msgs/DiagnosticArray with one status."""
    level_value = bytes([level]) if is_rclpy_class(
        types.DiagnosticArray) else int(level)
    status = {"level": level_value, "name": name, "message": message,
              "hardware_id": hardware_id,
              "values": [{"key": k, "value": str(v)}
                         for k, v in values.items()]}
    return build(types.DiagnosticArray, {"header": _header(stamp_ns, ""),
                                         "status": [status]},
                 types.typestore)


def estimate_from_messages(transform, scale=None,
                           pose=None) -> SimilarityEstimate:
    """Read a SimilarityEstimate back from the node's output messages."""
    tr = transform.transform
    t = np.array([tr.translation.x, tr.translation.y, tr.translation.z])
    q = [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]
    est = SimilarityEstimate(rotation=so3.from_quaternion(q), translation=t,
                             scale=1.0 if scale is None
                             else float(scale.vector.x))
    if pose is not None:
        cov6 = np.asarray(pose.pose.covariance, dtype=float).reshape(6, 6)
        est.covariance[np.ix_(ROS_ORDER, ROS_ORDER)] = cov6
    return est


def status_values(array_msg) -> Dict[str, str]:
    """Return the key/values of the first status of a DiagnosticArray."""
    status = array_msg.status[0]
    return {kv.key: kv.value for kv in status.values}


def status_level(array_msg) -> int:
    """Return the level (0..3) of the first status, either flavour."""
    level = array_msg.status[0].level
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)
