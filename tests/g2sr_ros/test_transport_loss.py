"""PublicationGaps: messages lost before a subscription, from publication sequence numbers."""
from g2sr_ros.transport_loss import PublicationGaps


def test_a_jump_in_the_numbers_counts_the_messages_in_between():
    gaps = PublicationGaps()
    assert [gaps.observe(n, 1) for n in (1, 2, 3, 7, 8, 20)] == [0, 0, 0, 3, 0, 11]


def test_the_first_message_and_a_restarted_publisher_count_nothing():
    gaps = PublicationGaps()
    assert gaps.observe(40, 1) == 0  # subscribed late: what came before was never ours to lose
    assert gaps.observe(41, 1) == 0
    assert gaps.observe(1, 1) == 0  # a new writer numbers from 1 again
    assert gaps.observe(3, 1) == 1


def test_several_publishers_or_no_numbers_count_nothing_and_start_over():
    gaps = PublicationGaps()
    assert [gaps.observe(n, 2) for n in (1, 1, 5, 2)] == [0, 0, 0, 0]  # interleaved writers: no attribution
    assert gaps.observe(9, 1) == 0  # one publisher left: a fresh start, not 9 - 2 - 1
    assert gaps.observe(12, 1) == 2
    assert gaps.observe(None, 1) == 0 and gaps.observe(14, 1) == 0  # a message without a number breaks the chain
    assert gaps.observe(0, 1) == 0 and gaps.observe(16, 1) == 0  # 0: the middleware gives none
