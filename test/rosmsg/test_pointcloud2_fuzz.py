"""
Fuzz: malformed PointCloud2 messages end in CloudFormatError and nothing else.

Random field tables, mutations of written messages and garbage members are
read by from_pointcloud2 (rosmsg/pointcloud2.py through pointfields.py).
"""


from lie_registration.clouds.cloud import Cloud, COV_FIELDS
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.pointfields import CloudFormatError
import numpy as np
from rosmsg.test_pointfields import FLAVOURS, make_msg, RB_CLOUD, spd, XYZ


NAMES = ["x", "y", "z", *COV_FIELDS, "covariance", "intensity", "", "x"]


def _random_table_msg(rng, flavour):
    rows = []
    for _ in range(rng.integers(0, 8)):
        valid = rng.random() < 0.85
        rows.append((str(rng.choice(NAMES)) if not valid else
                     str(rng.choice(NAMES[:-2] + [f"f{len(rows)}"])),
                     int(rng.integers(0, 48)),
                     int(rng.integers(1, 9) if valid else rng.integers(0, 11)),
                     int(1 if valid else rng.integers(0, 10))))
    if rng.random() < 0.5:                  # often a valid xyz first
        rows = XYZ + rows
    if rng.random() < 0.7:                  # mostly distinct names
        rows = list({r[0]: r for r in reversed(rows)}.values())[::-1]
    if flavour == "rclpy":
        rows = [r for r in rows if r[0]]
    point_step = int(rng.integers(0, 64))
    height, width = int(rng.integers(0, 4)), int(rng.integers(0, 6))
    row_step = max(0, width * point_step + int(rng.integers(-3, 8)))
    size = max(0, height * row_step + int(rng.choice([0, 0, 0, -1, 1, -7])))
    data = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
    return make_msg(flavour, rows, data, height, width, point_step,
                    row_step, bigendian=bool(rng.integers(0, 2)))


def _mutated_msg(rng, flavour):
    n = int(rng.integers(1, 12))
    cloud = Cloud(rng.normal(size=(n, 3)), spd(rng, n), attributes={
        "i": rng.integers(0, 9, size=(n, int(rng.integers(1, 3))))
        .astype(np.uint8)})
    msg = to_pointcloud2(cloud, RB_CLOUD, covariance_layout=str(
        rng.choice(["fields", "count6", "count9"])),
        dtype=rng.choice([np.float32, np.float64]))
    rows = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    data = bytes(msg.data)
    h, w, ps, rs = msg.height, msg.width, msg.point_step, msg.row_step
    what = rng.integers(0, 9)
    if what == 0:
        data = data[:int(rng.integers(0, len(data)))]
    elif what == 1:
        k = int(rng.integers(0, len(rows)))
        name, off, dt, cnt = rows[k]
        choice = rng.integers(0, 4)
        rows[k] = (name if choice else str(rng.choice(NAMES)) or "q",
                   off + int(rng.integers(-6, 7)) if choice == 1 else off,
                   int(rng.integers(0, 11)) if choice == 2 else dt,
                   int(rng.integers(0, 10)) if choice == 3 else cnt)
        rows[k] = (rows[k][0], max(rows[k][1], 0)) + rows[k][2:]
    elif what == 2:
        del rows[int(rng.integers(0, len(rows)))]
    elif what == 3:
        ps = max(0, ps + int(rng.integers(-8, 9)))
    elif what == 4:
        rs = max(0, rs + int(rng.integers(-8, 9)))
    elif what == 5:
        w, h = (w * h // 2, 2) if rng.random() < 0.5 else (w + 1, h)
        rs = w * ps
        data = (data * 2)[:h * rs]
    elif what == 6:                          # random bytes: NaN, not PSD
        data = rng.integers(0, 256, size=len(data), dtype=np.uint8).tobytes()
    elif what == 7:
        rows.append(rows[int(rng.integers(0, len(rows)))])
    else:
        data = bytes(rng.integers(0, 256, size=len(data), dtype=np.uint8)
                     & 0x7F)
    return make_msg(flavour, rows, data, h, w, ps, rs,
                    bigendian=bool(rng.integers(0, 2)))


GARBAGE = [None, -1, 1.5, "2", 2 ** 40, [], [1, 2], b"\x01", object(),
           np.int64(3), np.array([1, 2]), True]


def _garbage_msg(rng):
    msg = _random_table_msg(rng, "rosbags")
    target = rng.choice(["height", "width", "point_step", "row_step", "data",
                         "fields", "is_bigendian", "header", "field",
                         "frame_id", "sec"])
    value = GARBAGE[int(rng.integers(0, len(GARBAGE)))]
    if target == "field":
        if msg.fields:
            setattr(msg.fields[0], str(rng.choice(
                ["name", "offset", "datatype", "count"])), value)
    elif target == "frame_id":
        msg.header.frame_id = value
    elif target == "sec":
        msg.header.stamp.sec = value
    else:
        setattr(msg, str(target), value)
    return msg


def test_fuzz_only_cloud_format_errors():
    rng = np.random.default_rng(4242)
    outcomes = {"parsed": 0, "rejected": 0}
    for k in range(10000):
        flavour = FLAVOURS[k % 2]
        kind = k % 4
        if kind == 0:
            msg = _random_table_msg(rng, flavour)
        elif kind == 3:
            msg = _garbage_msg(rng)
        else:
            msg = _mutated_msg(rng, flavour)
        try:
            cloud, dropped = from_pointcloud2(msg, return_dropped=True)
        except CloudFormatError as err:
            assert str(err)
            outcomes["rejected"] += 1
            continue
        outcomes["parsed"] += 1
        assert len(cloud) + dropped == msg.height * msg.width
        assert np.isfinite(cloud.points).all()
    assert outcomes["parsed"] > 600 and outcomes["rejected"] > 5000, outcomes
