"""experiments/bench/tfprofile.py: the self times docs/roofline.md's op table is read from."""
import time

import tensorflow as tf

from experiments.bench.tfprofile import self_times


def test_self_times_count_each_op_once_within_the_traced_time(tmp_path):
    f = tf.function(lambda a: tf.reduce_sum(tf.matmul(a, a)), autograph=False)
    a = tf.random.normal([384, 384], seed=1)
    f(a).numpy()
    tf.profiler.experimental.start(str(tmp_path))
    t0 = time.perf_counter()
    for _ in range(5):
        f(a).numpy()
    wall = time.perf_counter() - t0
    tf.profiler.experimental.stop()
    times = self_times(str(tmp_path))
    matmuls = [k for k in times if "MatMul" in k]
    assert matmuls and sum(times[k] for k in matmuls) > 0
    assert all(v >= -1e-9 for v in times.values())
    # the executor's events hold the ops' events: counted without taking those off, the
    # matmuls (most of the time) would count twice and the sum pass 1.5x the time they all
    # ran in; a few percent over it is two threads' small ops overlapping, or the clocks
    assert "ExecutorState::Process" in times
    assert sum(times[k] for k in matmuls) <= wall
    assert sum(times.values()) <= 1.2 * wall
