import pytest

from g2sr_ros.sync import ApproxTimeSync

MS = 1_000_000


def test_pairs_within_slop_in_either_arrival_order():
    s = ApproxTimeSync(slop_s=0.01, timeout_s=1.0)
    assert s.add_image(100 * MS, "img0", now_s=0.0) == []
    (p,) = s.add_info(104 * MS, "info0", now_s=0.01)
    assert (p.stamp_ns, p.image, p.info) == (100 * MS, "img0", "info0")
    assert s.add_info(200 * MS, "info1", now_s=0.1) == []
    (p,) = s.add_image(200 * MS, "img1", now_s=0.1)
    assert (p.image, p.info) == ("img1", "info1")
    assert s.waiting == (0, 0) and s.pairs_made == 2


def test_nearest_partner_wins_and_each_message_is_used_once():
    s = ApproxTimeSync(slop_s=0.02)
    s.add_info(100 * MS, "a", 0.0)
    s.add_info(112 * MS, "b", 0.0)
    assert s.add_image(110 * MS, "img", 0.0)[0].info == "b"
    assert s.add_image(111 * MS, "img2", 0.0)[0].info == "a"  # b is used up; a still within slop
    assert s.add_image(113 * MS, "img3", 0.0) == []


def test_outside_slop_never_pairs_and_times_out_counted():
    s = ApproxTimeSync(slop_s=0.005, timeout_s=0.5)
    s.add_image(100 * MS, "img", 0.0)
    assert s.add_info(110 * MS, "info", 0.1) == []
    assert s.waiting == (1, 1)
    assert s.expire(0.7) == 1
    assert s.drops["image_unpaired"] == 1 and s.drops["camera_info_unpaired"] == 1
    assert s.waiting == (0, 0)


def test_missing_camera_info_drops_every_image_and_queue_stays_bounded():
    s = ApproxTimeSync(slop_s=0.01, timeout_s=100.0, max_queue=5)
    for k in range(20):
        assert s.add_image(k * 33 * MS, k, now_s=k * 0.033) == []
    assert s.waiting == (5, 0)
    assert s.drops["image_unpaired"] == 15


def test_bad_arguments():
    with pytest.raises(ValueError, match="slop_s"):
        ApproxTimeSync(slop_s=-1)
