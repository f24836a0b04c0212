"""g2sr_ros.window_plan: the windows a replay or benchmark runs."""
import pytest

from g2sr_ros.window_plan import plan_windows


def test_plan_windows_targets_are_never_context_frames():
    wins = plan_windows(20, views=3, gap=4)
    assert len(wins) == 12  # i + 8 < 20
    for w in wins:
        assert w.context == [w.context[0], w.context[0] + 4, w.context[0] + 8]
        assert w.targets == [w.context[0] + 2, w.context[0] + 6]
        assert not set(w.targets) & set(w.context)
    assert plan_windows(5, views=2, gap=4, stride=1)[-1].context == [0, 4]
    with pytest.raises(ValueError, match="gap"):
        plan_windows(10, views=2, gap=1)
