"""ROS 2 interop: PoseStamped CDR bytes against rosbags, the rmw_zenoh attachment, key and liveliness
tokens against rmw_zenoh's design doc, and a live ROS 2 publisher in another process."""
import struct
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext

from tracker.wire import ros2_cdr
from tracker.bench.zenoh import free_port, start_child, stop_child, synthetic_estimate
from tracker.wire.zenoh_config import ZenohSettings, close_session, open_session

rosbags = pytest.importorskip("rosbags.typesys")
TYPESTORE = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
PS = "geometry_msgs/msg/PoseStamped"


def _rosbags_msg(stamp_ns, frame_id, pos, quat):
    T = TYPESTORE.types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return T[PS](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame_id),
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
                                         orientation=T["geometry_msgs/msg/Quaternion"](
                                             x=quat[0], y=quat[1], z=quat[2], w=quat[3])))


@pytest.mark.parametrize("frame_id", ["", "c", "cam", "camera", "camera_color_optical_frame", "ü-frame"])
def test_pose_stamped_cdr_is_byte_exact_with_rosbags(frame_id):
    rng = np.random.default_rng(len(frame_id))
    stamp = 1_700_000_000_123_456_789 + len(frame_id)
    pos = rng.normal(size=3).tolist()
    q = rng.normal(size=4)
    q = (q / np.linalg.norm(q)).tolist()
    ours = ros2_cdr.encode_pose_stamped(stamp, frame_id, pos, q)
    theirs = bytes(TYPESTORE.serialize_cdr(_rosbags_msg(stamp, frame_id, pos, q), PS))
    assert ours == theirs
    back = TYPESTORE.deserialize_cdr(ours, PS)
    assert back.header.frame_id == frame_id
    assert back.header.stamp.sec * 10**9 + back.header.stamp.nanosec == stamp
    assert [back.pose.position.x, back.pose.position.y, back.pose.position.z] == pos
    dec = ros2_cdr.decode_pose_stamped(ours)
    assert dec.stamp_ns == stamp and dec.frame_id == frame_id and list(dec.orientation_xyzw) == q


def test_type_hash_matches_rosidl():
    assert TYPESTORE.hash_rihs01(PS) == ros2_cdr.POSE_STAMPED_HASH


def test_attachment_layout():
    gid = bytes(range(16))
    att = ros2_cdr.pack_attachment(7, 1_700_000_000_000_000_001, gid)
    assert len(att) == ros2_cdr.ATTACHMENT_SIZE == 33
    # rmw_zenoh design: int64 LE sequence, int64 LE source timestamp, 1-byte GID length (16), GID.
    assert att[:8] == struct.pack("<q", 7) and att[8:16] == struct.pack("<q", 1_700_000_000_000_000_001)
    assert att[16] == 16 and att[17:] == gid
    # rmw_zenoh writes it with zenoh-ext's serializer (int64, int64, std::array<uint8_t, 16>).
    ext = zenoh.ext.z_serialize((zenoh.ext.Int64(7), zenoh.ext.Int64(1_700_000_000_000_000_001), gid)).to_bytes()
    assert att == ext
    assert ros2_cdr.unpack_attachment(att) == (7, 1_700_000_000_000_000_001, gid)


def test_keys_and_tokens_match_rmw_zenoh_design_examples():
    # The examples in ros2/rmw_zenoh docs/design.md, rebuilt with our functions.
    string_t, string_h = "std_msgs::msg::dds_::String_", \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert ros2_cdr.topic_key(0, "/robot1/chatter", string_t, string_h) == \
        f"0/robot1/chatter/{string_t}/{string_h}"
    assert ros2_cdr.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == \
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert ros2_cdr.publisher_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "/", "talker", "/chatter",
                                    ros2_cdr.qos_keyexpr(None, 7), dds_type=string_t, type_hash=string_h) == \
        f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/{string_t}/{string_h}/::,7:,:,:,,"
    assert ros2_cdr.topic_key(0, "/any6d/cam/mug/pose") == \
        "0/any6d/cam/mug/pose/geometry_msgs::msg::dds_::PoseStamped_/" + ros2_cdr.POSE_STAMPED_HASH
    assert ros2_cdr.fully_qualified("a-b/7up", "/robot1") == "/robot1/a_b/_7up"


def test_live_ros2_publisher_in_another_process():
    port = free_port()
    session = open_session(ZenohSettings.loopback(port))
    got = []
    sub = session.declare_subscriber("0/any6d/**", lambda s: got.append(
        (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else None)))
    proc, info = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--objects", "mug",
                                     "--rate", "50", "--ros2", "--seconds", "20"])
    try:
        deadline = time.monotonic() + 10
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(got) >= 5, "no PoseStamped samples arrived"
        key, payload, att = got[-1]
        assert key == ros2_cdr.topic_key(0, "/any6d/cam/mug/pose")
        msg = TYPESTORE.deserialize_cdr(payload, PS)
        assert msg.header.frame_id == "camera_color_optical_frame"
        seq, src_ns, gid = ros2_cdr.unpack_attachment(att)
        first_seq = ros2_cdr.unpack_attachment(got[0][2])[0]
        assert seq > first_seq and abs(src_ns - time.time_ns()) < 60e9 and len(gid) == 16
        # The child publishes synthetic_estimate(0, "mug", n) for n = 0, 1, ...; seq counts from 1.
        ref = synthetic_estimate(0, "mug", seq - 1)
        assert np.allclose([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z], ref.position)
        # Graph tokens, so `ros2 topic list` sees the node and the topic.
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=3) if r.ok]
        zid = info["zid"]
        assert f"@ros2_lv/0/{zid}/0/0/NN/%/%/any6d_tracker" in tokens
        mp = [t for t in tokens if "/MP/" in t]
        assert mp == [f"@ros2_lv/0/{zid}/0/1/MP/%/%/any6d_tracker/%any6d%cam%mug%pose/"
                      f"geometry_msgs::msg::dds_::PoseStamped_/{ros2_cdr.POSE_STAMPED_HASH}/2::,5:,:,:,,"]
        assert gid == ros2_cdr.gid_for(mp[0])
    finally:
        rc, summary, err = stop_child(proc)
        sub.undeclare()
    assert rc == 0, err
    tokens = [r.ok for r in session.liveliness().get("@ros2_lv/0/**", timeout=2) if r.ok]
    assert tokens == []  # gone with the tracker
    close_session(session)
