"""The methods' optimizers: NeRF's learning-rate decay and a fused Adam step."""

from __future__ import annotations

from typing import Optional

import keras
import tensorflow as tf

from cheaper_nerf_tf.config import Config


def lr_schedule(lrate: float, cfg: Config) -> keras.optimizers.schedules.LearningRateSchedule:
    """The reference's decay: lr = lrate * 0.1 ** (step / --lrate_decay_steps); with a
    time budget (--max_seconds), BudgetDecay."""
    if cfg.train.max_seconds > 0:
        return BudgetDecay(lrate, cfg.train.lrate_budget_end)
    return keras.optimizers.schedules.ExponentialDecay(lrate, cfg.train.decay_steps, 0.1)


class BudgetDecay(keras.optimizers.schedules.LearningRateSchedule):
    """lr = lrate * end ** f for the elapsed fraction f in [0, 1] of a run's time budget;
    end by default 0.1 ** (1 / 2.5), NeRF's decay over --max_steps (0.4x at the end),
    with time for steps, so that a budget run's schedule does not depend on the machine's
    pace. The training loop sets f (`fraction`, a variable read inside the compiled step)
    before each step; it is not part of a checkpoint (the elapsed time is:
    training/trainer.py)."""

    END = 0.1 ** (1 / 2.5)  # as over max_steps by default

    def __init__(self, initial_learning_rate: float, end: Optional[float] = None):
        self.initial_learning_rate = float(initial_learning_rate)
        self.end = self.END if end is None else float(end)
        self.fraction = tf.Variable(0.0, trainable=False, dtype=tf.float32,
                                    name="budget_fraction")

    def __call__(self, step):
        f = tf.clip_by_value(self.fraction, 0.0, 1.0)
        return self.initial_learning_rate * tf.pow(self.end, f)

    def get_config(self):
        return {"initial_learning_rate": self.initial_learning_rate, "end": self.end}


def budget_schedule(optimizer: keras.optimizers.Optimizer):
    """The BudgetDecay an optimizer (or the one a LossScaleOptimizer wraps) runs on, or
    None."""
    inner = getattr(optimizer, "inner_optimizer", optimizer)
    schedule = getattr(inner, "_learning_rate", None)
    return schedule if isinstance(schedule, BudgetDecay) else None


def kernels_only(opt: keras.optimizers.Optimizer, variables) -> keras.optimizers.Optimizer:
    """opt with its weight decay (where it has one) on the MLP kernels of variables
    alone: not the biases, not a hash table."""
    if opt.weight_decay:
        opt.exclude_from_weight_decay(var_list=[v for v in variables if "kernel" not in v.path])
    return opt


def loss_scaled(cfg: Config, opt: keras.optimizers.Optimizer) -> keras.optimizers.Optimizer:
    """opt, loss-scaled under mixed_float16."""
    if cfg.train.precision == "mixed_float16":
        return keras.optimizers.LossScaleOptimizer(opt)
    return opt


class FusedAdam(keras.optimizers.Adam):
    """Keras's Adam with each variable's update one fused op: TensorFlow's
    ResourceApplyAdam, the same formula (lr_t = lr sqrt(1 - b2^t) / (1 - b1^t);
    m += (g - m)(1 - b1); v += (g^2 - v)(1 - b2); x -= lr_t m / (sqrt(v) + eps)) in one
    pass over the variable instead of about ten ops of as many passes: for the hash
    table's 0.9 M entries, less than half the time (docs/roofline.md), and the step's
    largest elementwise cost after the field. Weight decay (applied before update_step) and the
    slots are Keras's own, so checkpoints do not change. Under a strategy with several
    replicas, and with amsgrad, it is Keras's Adam.
    """

    def update_step(self, gradient, variable, learning_rate):
        if self.amsgrad or tf.distribute.get_strategy().num_replicas_in_sync > 1:
            return super().update_step(gradient, variable, learning_rate)
        dtype = variable.dtype
        step = tf.cast(self.iterations + 1, dtype)
        b1, b2 = tf.cast(self.beta_1, dtype), tf.cast(self.beta_2, dtype)
        index = self._get_variable_index(variable)
        tf.raw_ops.ResourceApplyAdam(
            var=variable.handle, m=self._momentums[index].handle,
            v=self._velocities[index].handle, beta1_power=tf.pow(b1, step),
            beta2_power=tf.pow(b2, step), lr=tf.cast(learning_rate, dtype), beta1=b1,
            beta2=b2, epsilon=tf.cast(self.epsilon, dtype), grad=tf.cast(gradient, dtype))
