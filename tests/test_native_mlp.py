"""The fused MLP op (native/mlp.cc) against its definition on every instruction set the
CPU runs, bfloat16 against the same products rounded, and the hash field and proposal
network through it against their own Keras layers: outputs, gradients, and a fit."""

import numpy as np
import pytest
import tensorflow as tf
from fuzz_mlp import ISAS, broken_mlp_inputs_are_refused, mlp_reference, mlp_run

from cheaper_nerf_tf import native
from cheaper_nerf_tf.fields.hash_field import HashField, for_backward, fused_dense
from cheaper_nerf_tf.fields.proposal_field import ProposalDensity

pytestmark = pytest.mark.skipif(not native.available(),
                                reason=f"C++ ops unavailable: {native.why_not()}")
NETS = [[32, 64, 16], [31, 64, 64, 3], [10, 16, 1], [3, 5], [1, 1], [17, 40, 33, 7],
        [100, 130]]
needs_bf16 = pytest.mark.skipif(not native.mlp_bf16(), reason="no AVX512-BF16 here")


def network(dims, n, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dims[0])).astype(np.float32)
    weights = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(np.float32)
               for a, b in zip(dims[:-1], dims[1:])]
    biases = [(0.1 * rng.normal(size=b)).astype(np.float32) for b in dims[1:]]
    return x, weights, biases, rng.normal(size=(n, dims[-1])).astype(np.float32)


def relative(a, b):
    return float(np.abs(np.asarray(a) - b).max(initial=0.0) / max(np.abs(b).max(initial=0.0), 1e-30))


@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("keep", [False, True])
def test_each_instruction_set_equals_the_definition_forward_and_backward(isa, keep):
    for i, dims in enumerate(NETS):
        for n in (0, 1, 47, 48, 49, 1000):
            case = network(dims, n, seed=i * 10 + n)
            got = mlp_run(*case, keep=keep, isa=isa)
            want = mlp_reference(*case, fused=isa != "portable")
            for g, w in zip([got[0], got[1], *got[2], *got[3]],
                            [want[0], want[1], *want[2], *want[3]]):
                assert g.shape == w.shape
                assert relative(g, w) < 1e-5, (dims, n)


def test_auto_takes_the_widest_instruction_set_the_cpu_runs():
    case = network([31, 64, 64, 3], 300, seed=1)
    auto, widest = mlp_run(*case), mlp_run(*case, isa=ISAS[0])
    for a, b in zip(auto[:2], widest[:2]):
        np.testing.assert_array_equal(a, b)


def test_mlp_isa_names_the_widest_instruction_set_the_op_runs():
    assert native.mlp_isa() == ISAS[0]


def test_a_training_trace_keeps_the_activations_where_this_cpu_gains_the_same_gradients():
    layers = [tf.keras.layers.Dense(64, activation="relu"), tf.keras.layers.Dense(3)]
    x = tf.constant(np.random.default_rng(2).normal(size=(500, 31)).astype(np.float32))

    def grads(training):
        @tf.function
        def run():
            with tf.GradientTape() as tape:
                tape.watch(x)
                if training:
                    with for_backward():
                        y = fused_dense(x, layers)
                else:
                    y = fused_dense(x, layers)
                loss = tf.reduce_sum(tf.square(y))
            return tape.gradient(loss, [x, *(v for layer in layers for v in layer.weights)])

        graph = run.get_concrete_function().graph
        keep = [op.get_attr("keep") for op in graph.get_operations() if op.type == "FusedMLP"]
        return run(), keep

    trained, keep_trained = grads(True)
    rendered, keep_rendered = grads(False)
    assert keep_trained == [native.mlp_keep()] and keep_rendered == [False]
    for a, b in zip(trained, rendered):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6, atol=1e-6)


def test_bad_input_is_refused_naming_what_is_wrong():
    broken_mlp_inputs_are_refused()


def rounded(a):
    """float32 -> the nearest bfloat16 (ties to even), as float32."""
    u = np.asarray(a, np.float32).view(np.uint32).astype(np.uint64)
    return (((u + 0x7FFF + ((u >> 16) & 1)) >> 16) << 16).astype(np.uint32).view(np.float32)


def bf16_reference(x, weights, biases, dy):
    """mlp_reference's quantities with every product's operands rounded to bfloat16, as
    the op rounds them (inputs, weights, activations, output gradients), in float64."""
    f = [np.asarray(rounded(w), np.float64) for w in weights]
    hs = [np.asarray(rounded(x), np.float64)]
    for i, b in enumerate(biases):
        z = hs[-1] @ f[i] + b
        if i + 1 < len(biases):
            hs.append(np.asarray(rounded(np.maximum(z, 0)), np.float64))
    dz, d_w, d_b = np.asarray(dy, np.float64), [], []
    for i in reversed(range(len(f))):
        d_b.insert(0, dz.sum(0))
        d_w.insert(0, hs[i].T @ rounded(dz))
        dh = rounded(dz) @ f[i].T
        dz = np.where(hs[i] > 0, dh, 0.0).astype(np.float32) if i else dh
    return z, dz, d_w, d_b


@needs_bf16
def test_bf16_equals_the_definition_of_its_rounded_products():
    for i, dims in enumerate(NETS):
        for n in (0, 1, 49, 1000):
            case = network(dims, n, seed=i + n)
            got = mlp_run(*case, bf16=True)
            want = bf16_reference(*case)
            for g, w in zip([got[0], got[1], *got[2], *got[3]],
                            [want[0], want[1], *want[2], *want[3]]):
                # the sums' order differs, and so now and then does an activation's
                # rounding to bfloat16 (one unit in 256 of it)
                assert relative(g, w) < 2e-3, (dims, n)
            exact = mlp_reference(*case)
            assert relative(got[0], exact[0]) < 0.03, dims  # bfloat16 against float32


def field_outputs(field, points, views):
    with tf.GradientTape() as tape:
        rgb, sigma = field.query(points, views)
        loss = tf.reduce_sum(rgb * [0.3, -1.0, 2.0]) + tf.reduce_sum(tf.math.log1p(sigma))
    variables = field.trainable_variables
    return [rgb.numpy(), sigma.numpy()], [g.numpy() for g in tape.gradient(loss, variables)]


def test_the_hash_field_runs_its_mlps_as_the_op_and_equals_its_keras_layers():
    field = HashField(kernel="native", log2_table_size=12, max_res=64).build_for(4)
    assert field.mlp_kernel == "fused"
    rng = np.random.default_rng(3)
    points = tf.constant(rng.uniform(-1.4, 1.4, (3000, 3)), tf.float32)
    views = tf.math.l2_normalize(tf.constant(rng.normal(size=(3000, 3)), tf.float32), -1)
    fused = field_outputs(field, points, views)
    field.layers_only = True
    assert field.mlp_kernel == "keras"
    reference = field_outputs(field, points, views)
    for got, want in zip(fused[0] + fused[1], reference[0] + reference[1]):
        assert relative(got, want) < 1e-4


def test_the_proposal_density_runs_the_op_and_equals_its_layers():
    net = ProposalDensity([-1.5] * 3 + [1.5] * 3, kernel="native").build_for()
    points = tf.random.stateless_uniform([2000, 3], [1, 2], -1.4, 1.4)
    with tf.GradientTape(persistent=True) as tape:
        fused = net(points)
        feats = net.encoding((points - net.lower) / net.extent)
        layers = tf.exp(net.out(net.hidden(feats))[:, 0])
    assert relative(fused, layers) < 1e-5
    for a, b in zip(tape.gradient(fused, net.trainable_variables),
                    tape.gradient(layers, net.trainable_variables)):
        assert relative(a, b) < 1e-4


def fit(field, steps=40):
    """Adam on the field's rgb and density against a fixed smooth target; the losses."""
    rng = np.random.default_rng(5)
    points = tf.constant(rng.uniform(-1.4, 1.4, (4096, 3)), tf.float32)
    views = tf.math.l2_normalize(tf.constant(rng.normal(size=(4096, 3)), tf.float32), -1)
    target = 0.5 + 0.4 * tf.sin(3.0 * points)
    opt = tf.keras.optimizers.Adam(1e-2)

    @tf.function
    def step():
        with tf.GradientTape() as tape:
            rgb, sigma = field.query(points, views)
            loss = tf.reduce_mean((rgb - target) ** 2) + 1e-3 * tf.reduce_mean(
                (tf.math.log1p(sigma) - 1.0) ** 2)
        grads = tape.gradient(loss, field.trainable_variables)
        opt.apply_gradients(zip(grads, field.trainable_variables))
        return loss

    return [float(step()) for _ in range(steps)]


@pytest.mark.parametrize("policy", ["float32", "mixed_bfloat16"])
def test_a_fit_through_the_op_follows_the_keras_layers(policy):
    """Same start, same data: the op's training curve is the layers' (float32), or as
    close as bfloat16 products make it (mixed_bfloat16, the op where the CPU runs it).
    40 steps take the loss from 0.072 to about 0.001; past some 60 the two runs' float
    rounding grows into different curves (Adam at a loss of 1e-5), so they stop here."""
    def fresh(layers_only=False):
        tf.keras.utils.set_random_seed(0)
        field = HashField(kernel="native", log2_table_size=12, max_res=64).build_for(4)
        field.set_mlp_policy(policy)
        field.layers_only = layers_only
        return field

    field = fresh()
    expected = "fused" if policy == "float32" else (
        "fused_bf16" if native.mlp_bf16() else "keras")
    assert field.mlp_kernel == expected
    op = fit(field)
    layers = fit(fresh(layers_only=True))
    assert op[-1] < 0.1 * op[0], "the op's gradient did not train the field"
    tolerance = 0.02 if policy == "float32" else 0.1
    assert abs(op[-1] - layers[-1]) < tolerance * layers[-1], (op[-1], layers[-1])
