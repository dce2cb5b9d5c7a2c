"""experiments/bench/tfprofile.py: the self times docs/roofline.md's op table is read from."""
import pytest
import tensorflow as tf

from experiments.bench.tfprofile import line_self_times, self_times, thread_lines

PS = 10**12


def test_nested_events_count_each_moment_once():
    # a 10-s step holding a 6-s matmul (with a 1-s copy inside it) and a 2-s add after it
    events = [(0, 10 * PS, "Step"), (1 * PS, 7 * PS, "MatMul"), (2 * PS, 3 * PS, "Copy"),
              (7 * PS, 9 * PS, "Add"), (12 * PS, 13 * PS, "Step")]
    times = line_self_times(events)
    assert times == pytest.approx({"Step": 3.0, "MatMul": 5.0, "Copy": 1.0, "Add": 2.0})
    # an event that starts where another ends is not inside it
    assert line_self_times([(0, PS, "A"), (PS, 2 * PS, "B")]) == pytest.approx(
        {"A": 1.0, "B": 1.0})


def test_a_real_profile_sums_per_thread_to_its_outermost_events(tmp_path):
    f = tf.function(lambda a: tf.reduce_sum(tf.matmul(a, a)), autograph=False)
    a = tf.random.normal([384, 384], seed=1)
    f(a).numpy()
    tf.profiler.experimental.start(str(tmp_path))
    for _ in range(5):
        f(a).numpy()
    tf.profiler.experimental.stop()
    lines = thread_lines(str(tmp_path))
    assert lines
    for events in lines:
        times = line_self_times(events)
        assert all(v >= -1e-9 for v in times.values())
        # without taking the inner events off, the executor's events (which hold the ops')
        # would count the ops twice and the line's sum would pass its outermost events'
        outer, reach = 0.0, -1
        for begin, end, _ in sorted(events, key=lambda e: (e[0], -e[1])):
            if begin >= reach:
                outer += (end - begin) / PS
                reach = end
        assert sum(times.values()) == pytest.approx(outer, rel=1e-6, abs=1e-9)
    times = self_times(str(tmp_path))
    assert "ExecutorState::Process" in times
    assert sum(v for k, v in times.items() if "MatMul" in k) > 0
