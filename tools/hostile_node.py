"""
registration_node through DDS: a malformed cloud, then a good pair.

Part of tools/hostile_pass.py: writes the bag at argv[1], runs the node
in this process on it (ros/online.py) and exits 0 when the good pair came
out and the bad one was reported as an error.
"""

import sys
from lie_registration.clouds import simulate
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg import bags
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.ros.online import replay_through_node

src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180)
store = bags.typestore()
cls = store.types[bags.POINTCLOUD2]
path = sys.argv[1]
with bags.AtomicBagWriter(path, "sqlite3") as out:
    for k, bad in ((0, True), (1, False)):
        stamp = (10 + k) * 10 ** 9
        for topic, cloud in (("/source/points", src),
                             ("/target/points", tgt)):
            cloud.stamp = stamp
            msg = to_pointcloud2(cloud, cls, typestore=store)
            if bad and topic == "/target/points":
                msg.data = msg.data[:len(msg.data) // 2]
            out.write(topic, bags.POINTCLOUD2, stamp + (k * 10 ** 8), msg)
cfg = NodeConfig()
cfg.set("node.worker_queue", 4)
run = replay_through_node(path, cfg, expected=2, timeout=90)
print(f"outputs {len(run.outputs)}, errors {len(run.errors)}: "
      f"{[e.get('error', e) for e in run.errors][:1]}")
sys.exit(0 if len(run.outputs) == 1 and run.errors else 1)
