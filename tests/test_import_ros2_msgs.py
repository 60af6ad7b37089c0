"""usseg.ros2_msgs: definitions parse in mcap-ros2-support and messages round-trip."""

import io

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from usseg import ros2_msgs as rm


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def test_all_message_types_round_trip():
    buf = io.BytesIO()
    w = Writer(buf)
    S = rm.register_all(w)
    assert set(S) == set(rm.MSGDEFS)
    img = (np.arange(20 * 30) % 256).astype(np.uint8).reshape(20, 30)
    img16 = (np.arange(20 * 30) * 50).astype(np.uint16).reshape(20, 30)
    rgb = np.dstack([img, img // 2, 255 - img])
    T = np.eye(4)
    T[:3, :3] = _rot(0.2, -1.0, 2.5)
    T[:3, 3] = [10.0, -20.0, 300.0]
    w.write_message("/img", S[rm.IMAGE], rm.image_msg(img, 5), log_time=5)
    w.write_message("/img16", S[rm.IMAGE], rm.image_msg(img16, 5), log_time=5)
    w.write_message("/rgb", S[rm.IMAGE], rm.image_msg(rgb, 5, encoding="rgb8"), log_time=5)
    w.write_message("/cimg", S[rm.COMPRESSED_IMAGE], rm.compressed_image_msg(img, 5), log_time=5)
    w.write_message("/pose", S[rm.POSE_STAMPED], rm.pose_stamped_msg(T, 1_500_000_000), log_time=6)
    w.write_message("/tf", S[rm.TF_MESSAGE], rm.tf_msg([rm.transform_stamped(T, 6, "base", "probe")]), log_time=6)
    w.write_message("/wr", S[rm.WRENCH_STAMPED], rm.wrench_stamped_msg([1, 2, 3], [0, 0, 1], 7), log_time=7)
    w.write_message("/pc", S[rm.POINT_CLOUD2], rm.point_cloud2_msg(np.ones((5, 3)), 7), log_time=7)
    w.write_message("/mk", S[rm.MARKER], rm.marker_msg(7, [[0, 0, 0], [1, 2, 3]]), log_time=7)
    w.finish()
    buf.seek(0)
    seen = {}
    for sch, ch, _msg, dec in make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        seen[ch.topic] = (sch.name, dec)
    assert np.array_equal(rm.decode_image(seen["/img"][1]), img)
    assert np.array_equal(rm.decode_image(seen["/img16"][1]), img16)
    got_rgb = rm.decode_image(seen["/rgb"][1])
    assert np.array_equal(got_rgb, rgb)
    assert rm.to_gray_u8(got_rgb, "rgb8").shape == img.shape
    assert np.array_equal(rm.decode_compressed_image(seen["/cimg"][1]), img)
    pose = seen["/pose"][1]
    assert rm.stamp_ns(pose.header.stamp) == 1_500_000_000
    assert pose.pose.position.z == pytest.approx(0.3)  # metres on the wire
    assert np.allclose(rm.pose_to_matrix_mm(pose.pose), T)
    assert np.allclose(rm.transform_to_matrix_mm(seen["/tf"][1].transforms[0].transform), T)
    assert seen["/mk"][1].points[1].z == pytest.approx(0.003)


def test_unknown_encoding_lists_supported():
    msg = rm.image_msg(np.zeros((4, 4), np.uint8), 0)
    msg["encoding"] = "yuv422"
    with pytest.raises(rm.UnsupportedEncoding, match="mono8"):
        rm.decode_image(rm.as_namespace(msg))


def test_quaternion_matrix_inverse():
    for angles in [(0, 0, 0), (np.pi, 0, 0), (0, np.pi, 0), (0.3, 2.9, -1.2), (np.pi / 2, np.pi / 2, 0)]:
        R = _rot(*angles)
        assert np.allclose(rm.quat_to_matrix(*rm.matrix_to_quat(R)), R, atol=1e-9)
