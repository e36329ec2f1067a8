"""
What launch/registration.launch.py makes of its arguments (no launch import).

``NODE_ARGUMENTS`` maps each launch argument a ROS user sets at launch to
the node parameter it sets; its type, description and choices come from
the parameter's metadata, so a new one is one line (``"name":
"section.field"``).  An argument left empty passes nothing, so the value
comes from ``params_file`` (or the parameter's default); ``node_parameters``
turns the given ones into typed values (a wrong one is a one-line
ConfigError, a ValueError, naming the argument, which ``ros2 launch``
prints).

``input_topics`` resolves the node's input topics as the node will (a
relative name lands in the namespace), ``rviz_config`` writes the RViz
file with those topics and the node's outputs, so RViz follows the
arguments; ``bag_arguments`` is the command line of ``bag_replay`` for
``bag:=PATH`` (with /clock; the node then uses sim time).
"""

import os
import tempfile
from typing import Dict, List, Optional

import yaml

from lie_registration.registration.config import ConfigError
from lie_registration.rosmsg.node_config import NodeConfig

NODE_NAME = "registration_node"
NODE_ARGUMENTS = {
    "mode": "node.mode",
    "model": "estimation.model",
    "odom_frame": "node.odom_frame",
    "base_frame": "node.base_frame",
    "sensor_to_base": "node.sensor_to_base",
    "publish_tf": "node.publish_tf",
    "publish_odom_tf": "node.publish_odom_tf",
    "publish_extrinsic_tf": "node.publish_extrinsic_tf",
    "publish_aligned": "node.publish_aligned",
}
# Launch defaults other than "from params_file": the mode is always the
# launch's (RViz and the bag player follow it), RViz shows ~/aligned.
LAUNCH_DEFAULTS = {"mode": "pair", "publish_aligned": "true"}
# Topic arguments: (argument, the node's input name, default, description).
TOPIC_ARGUMENTS = (
    ("source_topic", "source/points", "/source/points",
     "pair mode: the clouds to map (remaps source/points)"),
    ("target_topic", "target/points", "/target/points",
     "pair mode: the reference clouds (remaps target/points)"),
    ("points_topic", "points", "/points",
     "sequential mode: the cloud stream (remaps points)"),
)
# bag_replay waits this long for the node to subscribe, then this long
# for its warm-up (compiled kernels loaded from the cache) before playing.
BAG_WAIT_FOR_NODE_S = 30.0
BAG_START_DELAY_S = 2.0
# Display names in config/registration.rviz and what each shows.
RVIZ_DISPLAYS = {"Source cloud": "source_topic",
                 "Target cloud": "target_topic",
                 "Sequential input": "points_topic",
                 "Aligned source": "~/aligned", "Odometry": "~/odom",
                 "Pose with covariance": "~/pose"}
RVIZ_PAIR_ONLY = ("Source cloud", "Target cloud", "Aligned source")
RVIZ_SEQUENTIAL_ONLY = ("Sequential input", "Odometry")


def describe(argument: str) -> str:
    """Return the launch argument's description (from the parameter's)."""
    name = NODE_ARGUMENTS[argument]
    meta = NodeConfig.metadata(name)
    text = f"{name}: {meta['description']}"
    if meta.get("choices"):
        text += f" (one of: {', '.join(meta['choices'])})"
    if argument in LAUNCH_DEFAULTS:
        return text
    return text + "; empty: params_file's value"


def choices(argument: str) -> Optional[List[str]]:
    """Return the values a node argument takes (launch checks them)."""
    meta = NodeConfig.metadata(NODE_ARGUMENTS[argument])
    given = list(meta.get("choices") or ()) or (
        ["true", "false"] if meta["type"] in (bool, "bool") else [])
    if not given:
        return None
    return given if argument in LAUNCH_DEFAULTS else given + [""]


def _parse(argument: str, text: str):
    name = NODE_ARGUMENTS[argument]
    config = NodeConfig()
    kind = config.metadata(name)["type"]
    try:
        value = text if kind in (str, "str") else yaml.safe_load(text)
        config.set(name, value)
    except (ConfigError, yaml.YAMLError) as err:
        raise ConfigError(f"launch argument {argument}:={text!r}: "
                          f"{err}".replace("\n", " ")) from None
    return config.flat()[name]


def node_parameters(values: Dict[str, str]) -> Dict[str, object]:
    """
    Return {node parameter: typed value} for the non-empty node arguments.

    ``values`` maps launch argument names to their (string) values; raises
    ConfigError naming the argument whose value the parameter refuses.
    """
    return {NODE_ARGUMENTS[arg]: _parse(arg, text)
            for arg, text in values.items()
            if arg in NODE_ARGUMENTS and text.strip() != ""}


def namespace_prefix(namespace: str) -> str:
    """Return ``/ns`` for a namespace given as ``ns``, ``/ns/`` or ``''``."""
    ns = namespace.strip().strip("/")
    return f"/{ns}" if ns else ""


def resolve(topic: str, namespace: str) -> str:
    """Resolve ``topic`` as the node will in ``namespace`` (no ``~``)."""
    if topic.startswith("/"):
        return topic
    return f"{namespace_prefix(namespace)}/{topic}"


def input_topics(values: Dict[str, str]) -> Dict[str, str]:
    """Return {topic argument: resolved topic} from the launch values."""
    ns = values.get("namespace", "")
    return {arg: resolve(values.get(arg) or default, ns)
            for arg, _, default, _ in TOPIC_ARGUMENTS}


def remappings(values: Dict[str, str]) -> List[tuple]:
    """Return the remapping rules: the node's input names to the topics."""
    return [(name, values.get(arg) or default)
            for arg, name, default, _ in TOPIC_ARGUMENTS]


def rviz_config(template: str, values: Dict[str, str],
                out_dir: Optional[str] = None) -> str:
    """
    Write the RViz file for these launch values; return its path.

    The template's displays get the resolved topics (inputs, and the
    node's outputs in its namespace), the displays of the other mode are
    off, and the fixed frame is ``fixed_frame``.  A new file in a new
    temporary directory (or ``out_dir``) each time.
    """
    with open(template) as f:
        doc = yaml.safe_load(f)
    topics = input_topics(values)
    node = f"{namespace_prefix(values.get('namespace', ''))}/{NODE_NAME}"
    mode = values.get("mode") or "pair"
    manager = doc["Visualization Manager"]
    for display in manager["Displays"]:
        what = RVIZ_DISPLAYS.get(display.get("Name"))
        if what is None:
            continue
        display["Topic"]["Value"] = (node + what[1:] if what.startswith("~")
                                     else topics[what])
        if display["Name"] in RVIZ_PAIR_ONLY + RVIZ_SEQUENTIAL_ONLY:
            display["Enabled"] = display["Name"] in (
                RVIZ_PAIR_ONLY if mode == "pair" else RVIZ_SEQUENTIAL_ONLY)
    if values.get("fixed_frame"):
        manager["Global Options"]["Fixed Frame"] = values["fixed_frame"]
    out_dir = out_dir or tempfile.mkdtemp(prefix="lie_registration_rviz_")
    path = os.path.join(out_dir, "registration.rviz")
    with open(path, "x") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    return path


def bag_arguments(values: Dict[str, str]) -> List[str]:
    """Return bag_replay's arguments for ``bag:=PATH`` (the node's inputs)."""
    topics = input_topics(values)
    mode = values.get("mode") or "pair"
    played = ([topics["source_topic"], topics["target_topic"]]
              if mode == "pair" else [topics["points_topic"]])
    return [values["bag"], "--clock", "--rate", values.get("rate") or "1.0",
            "--wait-for-subscribers", f"{BAG_WAIT_FOR_NODE_S:g}",
            "--delay", f"{BAG_START_DELAY_S:g}", "--topics"] + played


def use_sim_time(values: Dict[str, str]) -> bool:
    """``use_sim_time``: as given, else on exactly when a bag is played."""
    given = values.get("use_sim_time", "").strip().lower()
    if given in ("true", "false"):
        return given == "true"
    if given:
        raise ConfigError(f"launch argument use_sim_time:={given!r}: must be "
                          f"true, false or empty")
    return bool(values.get("bag"))


def truth(values: Dict[str, str], argument: str) -> bool:
    """Return a true/false launch argument, refusing anything else."""
    text = values.get(argument, "").strip().lower()
    if text not in ("true", "false"):
        raise ConfigError(f"launch argument {argument}:={text!r}: must be "
                          f"true or false")
    return text == "true"
